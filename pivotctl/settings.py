"""What a training setting may hold, wherever one is read from a file: a tune file's ``[train]`` and
``[search]`` tables, and a run file's ``config`` on ``train --resume``, checked against the one declaration
of :class:`~pivotctl.presets.TrainConfig`'s fields (see :mod:`pivotctl.presets`).
"""

from __future__ import annotations

import typing
from typing import Any

from pivotctl.errors import InputError
from pivotctl.presets import TrainConfig
from pivotctl.tables import validated

HINTS = typing.get_type_hints(TrainConfig, include_extras=True)
"""Each TrainConfig field's annotation: its type, with its range or choices."""


class SettingError(InputError):
    """A setting of the wrong type, out of its range, or not one of its choices; the message says which."""


def check(where: str, name: str, value: Any, source: str = "") -> Any:
    """``value`` (plain data, as a file holds it) for the TrainConfig field ``name``, checked against the
    field's annotation; a message names it ``where`` in ``source``. A float may be given as a whole number;
    a tuple comes back as the list a file gives."""
    checked = validated(HINTS[name], value, source, SettingError, where)
    return list(checked) if isinstance(checked, tuple) else checked


def train_config(table: dict[str, Any], where: str) -> TrainConfig:
    """The TrainConfig of a table of settings (a run file's ``config``, ``where`` in messages), every one
    checked against its field's annotation, the defaults for those it leaves out."""
    return validated(TrainConfig, table, "", SettingError, where)
