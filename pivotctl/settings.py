"""What a training setting may hold, wherever one is read from a file: a tune file's ``[train]`` and
``[search]`` tables, and a run file's ``config`` on ``train --resume``.

One table of bounds for both, so that a run file cannot hold a type, a value or a choice that a tune
file may not: each :class:`~pivotctl.presets.TrainConfig` field is checked for its type, its range
(the counts capped as ``pivotctl train``'s) and, where it names something fixed, its choices. Part
and backend names depend on the scene and the installed backends, and are checked where those are
known.
"""

from __future__ import annotations

import math
import reprlib
import types
import typing
from typing import Any

from pivotctl import caps
from pivotctl.presets import TrainConfig
from pivotctl.scripted import TUNINGS

HINTS = typing.get_type_hints(TrainConfig)
"""Each TrainConfig field's type."""
RANGES: dict[str, tuple[float, float]] = {
    "total_steps": (1, caps.TRAIN_STEPS_MAX),
    "n_envs": (1, caps.ENVS_MAX), "rollout_steps": (1, caps.TRAIN_STEPS_MAX), "batch_size": (1, caps.TRAIN_STEPS_MAX),
    "n_epochs": (1, caps.EPOCHS_MAX), "learning_rate": (0, 1), "gamma": (0, 1), "gae_lambda": (0, 1), "clip_range": (0, 10),
    "ent_coef": (0, 10), "vf_coef": (0, 10), "max_grad_norm": (0, 1e3), "target_kl": (0, 10),
    "net_arch": (1, caps.NETWORK_WIDTH_MAX), "log_std_init": (-20, 2), "demos": (0, caps.DEMOS_MAX),
    "demo_epochs": (1, caps.EPOCHS_MAX), "demo_noise": (0, 1), "demo_anchor": (0, caps.EPOCHS_MAX),
    "eval_every": (1, caps.TRAIN_STEPS_MAX), "eval_runs": (1, caps.RUNS_PER_CELL_MAX),
    "checkpoint_every": (1, caps.TRAIN_STEPS_MAX), "demo_command_noise": (0, 1), "demo_grip_expectile": (0.01, 0.99),
}
"""Inclusive range of each numeric setting (of each item, for a list). The grip's expectile must lie
strictly between 0 and 1 (:class:`pivotctl.demos.Imitation`)."""
CHOICES = {"lr_schedule": ("constant", "linear"), "demo_tuning": tuple(TUNINGS)}
"""The values a setting that names something may take."""
KINDS: dict[type, tuple[str, str, typing.Callable[[Any], bool]]] = {
    bool: ("true or false", "booleans", lambda v: type(v) is bool),
    int: ("a whole number", "whole numbers", lambda v: type(v) is int),
    float: ("a number", "numbers", lambda v: type(v) is int or (type(v) is float and math.isfinite(v))),
    str: ("a string", "strings", lambda v: isinstance(v, str)),
}
"""How a message names one value and several of each type a TrainConfig field has, and the values that are one."""


class SettingError(ValueError):
    """A setting of the wrong type, out of its range, or not one of its choices; the message says which."""


def check(where: str, name: str, value: Any) -> Any:
    """``value`` for the TrainConfig field ``name`` (``where`` names it in messages): of the field's type,
    in its range, a known choice. A float may be given as a whole number; lists come back as lists."""
    if name not in HINTS:
        raise SettingError(f"unknown training setting {where}")
    checked = typed(where, value, HINTS[name])
    listed = isinstance(checked, list)
    items = checked if listed else [checked]
    if name in RANGES:
        low, high = RANGES[name]
        for i, item in enumerate(items):
            if item is not None and not low <= item <= high:
                at = f"{where}[{i}]" if listed else where
                raise SettingError(f"{at} must be between {_number(low)} and {_number(high)}, got {item}")
    if name == "net_arch" and len(items) > caps.NETWORK_LAYERS_MAX:
        raise SettingError(f"{where} has {len(items)} layers; at most {caps.NETWORK_LAYERS_MAX}")
    if name in CHOICES and checked is not None and checked not in CHOICES[name]:
        raise SettingError(f"unknown {where} {checked!r}; choose from {', '.join(CHOICES[name])}")
    return checked


def typed(where: str, value: Any, hint: Any) -> Any:
    """``value`` checked against the type ``hint``: a float may be written as a whole number, a tuple as a
    list; ``X | None`` takes an X or None (a run file's null; TOML has none)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        return None if value is None else typed(where, value, next(arg for arg in args if arg is not type(None)))
    if origin is tuple:
        any_length = len(args) == 2 and args[1] is Ellipsis
        if not isinstance(value, list) or not value or not (any_length or len(value) == len(args)):
            size = "a list of" if any_length else f"a list of {len(args)}"
            raise SettingError(f"{where} must be {size} {KINDS[args[0]][1]}, got {reprlib.repr(value)}")
        return [typed(f"{where}[{i}]", item, args[0] if any_length else args[i]) for i, item in enumerate(value)]
    kind, _, fits = KINDS[hint]
    if not fits(value):
        raise SettingError(f"{where} must be {kind}, got {reprlib.repr(value)}")
    return float(value) if hint is float else value


def _number(bound: float) -> str:
    """A bound as a message writes it: a count in full, a fraction in few digits."""
    return f"{bound:,}" if isinstance(bound, int) else f"{bound:g}"
