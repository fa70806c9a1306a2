"""The one table of what a training setting may hold, for tune files and run files alike."""

import dataclasses
import typing

import pytest

from pivotctl import settings
from pivotctl.presets import PRESETS

NUMBERS = {int, float}


def _numeric(hint) -> bool:
    args = typing.get_args(hint)
    return hint in NUMBERS or any(arg in NUMBERS for arg in args)


def test_every_numeric_setting_has_a_range_and_every_named_one_its_choices():
    for name, hint in settings.HINTS.items():
        if _numeric(hint):
            assert name in settings.RANGES, name
    assert set(settings.RANGES) <= set(settings.HINTS)
    assert set(settings.CHOICES) <= set(settings.HINTS)


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_preset_lies_within_the_table(preset):
    for field in dataclasses.fields(PRESETS[preset]):
        value = getattr(PRESETS[preset], field.name)
        settings.check(field.name, field.name, list(value) if isinstance(value, tuple) else value)


def test_a_float_may_be_a_whole_number_a_tuple_a_list_and_an_optional_none():
    assert settings.check("x", "learning_rate", 1) == 1.0 and type(settings.check("x", "learning_rate", 1)) is float
    assert settings.check("x", "log_std_init", [-3, -4.5]) == [-3.0, -4.5]
    assert settings.check("x", "target_kl", None) is None and settings.check("x", "demo_tuning", None) is None


@pytest.mark.parametrize(("name", "value", "message"), [
    ("gamma", 1.5, "x must be between 0 and 1, got 1.5"),
    ("gamma", float("nan"), "x must be a number, got nan"),
    ("n_epochs", 2.0, "x must be a whole number, got 2.0"),
    ("normalize_reward", 1, "x must be true or false, got 1"),
    ("log_std_init", [0.0], "x must be a list of 2 numbers, got [0.0]"),
    ("net_arch", [], "x must be a list of whole numbers, got []"),
    ("net_arch", [64, 0], "x[1] must be between 1 and 4,096, got 0"),
    ("lr_schedule", "cosine", "unknown x 'cosine'; choose from constant, linear"),
    ("total_steps", 0, "x must be between 1 and 100,000,000, got 0"),
    ("nope", 1, "unknown training setting x"),
])
def test_a_value_outside_the_table_is_refused_with_what_and_why(name, value, message):
    with pytest.raises(settings.SettingError) as caught:
        settings.check("x", name, value)
    assert str(caught.value) == message
