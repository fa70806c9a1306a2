"""Comma-separated lists as the command line takes them (``--parts 1,2``, ``--backend mujoco,pybullet``,
``--seeds 0,1,2``, ``--targets -20,0,20``): the rules every such option keeps, in one place. Only the
standard library: the options are checked before anything heavy is imported."""

from __future__ import annotations

import reprlib
from collections.abc import Sequence
from typing import TypeVar

from pivotctl.errors import InputError

T = TypeVar("T")


def comma_items(text: str, option: str) -> list[str]:
    """The items of ``text``, stripped; :class:`InputError` for an empty item beside others (``1,,2``,
    ``mujoco,``), a slip that may have lost one. A text of no item at all is left to the option's own check."""
    items = [item.strip() for item in text.split(",")]
    if any(items) and not all(items):
        raise InputError(f"{option} {reprlib.repr(text)} has an empty item; separate the items by single commas")
    return items


def refuse_repeats(values: Sequence[T], text: str, option: str, show=repr) -> None:
    """:class:`InputError` naming the first of ``values`` (the items of ``text``) given twice, as ``show``
    writes it: twice is a slip, not a weight."""
    twice = next((value for i, value in enumerate(values) if value in values[:i]), None)
    if twice is not None:
        raise InputError(f"{option} {reprlib.repr(text)} names {show(twice)} twice")
