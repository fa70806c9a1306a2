"""Strict JSON for every ``--json`` print and results file.

Python's :mod:`json` writes ``NaN`` and ``Infinity``, which are not JSON: one simulation that blew
up, or the mean of no values, would make a whole report unreadable to a strict parser. Here every
non-finite float becomes ``null``, and ``allow_nan=False`` makes sure none slipped through.
"""

from __future__ import annotations

import json
import math
from typing import Any


def finite(value: Any) -> Any:
    """``value`` with every non-finite float, at any depth in dicts, lists and tuples, replaced by None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: finite(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [finite(item) for item in value]
    return value


def dumps(value: Any, **kwargs: Any) -> str:
    """``value`` as strict JSON (see :func:`finite`); keyword arguments as for :func:`json.dumps`."""
    return json.dumps(finite(value), allow_nan=False, **kwargs)
