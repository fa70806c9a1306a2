"""What a training setting may hold, declared once on TrainConfig's fields, for tune files and run files alike."""

import dataclasses
import subprocess
import sys
import typing

import pytest

from pivotctl import settings, tables
from pivotctl.presets import PRESETS, TrainConfig
from pivotctl.tunings import TUNINGS

NAMED = ("eval_parts", "train_backends")
"""The settings whose strings name parts or backends, which depend on the scene and the installed backends."""


def _leaves(hint):
    """The annotations of the single values a setting holds: itself, or its tuple's items, without ``| None``."""
    hint = tables._unoptional(hint)
    base = _base(hint)
    if typing.get_origin(base) is tuple:
        return [tables._unoptional(arg) for arg in typing.get_args(base) if arg is not Ellipsis]
    return [hint]


def _base(hint):
    return typing.get_args(hint)[0] if typing.get_origin(hint) is typing.Annotated else hint


@pytest.mark.parametrize("name", sorted(settings.HINTS))
def test_every_numeric_setting_declares_a_range_and_every_named_one_its_choices(name):
    for leaf in _leaves(settings.HINTS[name]):
        base = _base(leaf)
        if base in (int, float):
            assert {"ge", "le"} <= tables._bounds(leaf).keys(), name
        elif base is str:
            assert name in NAMED, name
        else:
            assert base is bool or typing.get_origin(base) is typing.Literal, name


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_every_preset_lies_within_its_declared_ranges(preset):
    config = PRESETS[preset]
    assert settings.train_config(dataclasses.asdict(config), "config") == config


def test_a_float_may_be_a_whole_number_a_tuple_a_list_and_an_optional_none():
    assert settings.check("x", "learning_rate", 1) == 1.0 and type(settings.check("x", "learning_rate", 1)) is float
    assert settings.check("x", "log_std_init", [-3, -4.5]) == [-3.0, -4.5]
    assert settings.check("x", "target_kl", None) is None and settings.check("x", "demo_tuning", None) is None
    config = settings.train_config({"net_arch": [32, 16], "learning_rate": 1}, "config")
    assert config == TrainConfig(net_arch=(32, 16), learning_rate=1.0) and type(config.learning_rate) is float


def test_the_teachers_tunings_are_the_choices_of_demo_tuning():
    for name in TUNINGS:
        assert settings.check("x", "demo_tuning", name) == name
    with pytest.raises(settings.SettingError, match="must be one of 'jumping', 'smoothed' or 'tilted', got 'x'"):
        settings.check("x", "demo_tuning", "x")


@pytest.mark.parametrize(("name", "value", "message"), [
    ("gamma", 1.5, "x in t.toml must be between 0 and 1, got 1.5"),
    ("gamma", float("nan"), "x in t.toml must be a finite number, got nan"),
    ("learning_rate", "fast", "x in t.toml must be a finite number, got 'fast'"),
    ("n_epochs", 2.0, "x in t.toml must be a whole number, got 2.0"),
    ("normalize_reward", 1, "x in t.toml must be true or false, got 1"),
    ("log_std_init", [0.0], "x in t.toml must be a list of 2 numbers, got [0.0]"),
    ("net_arch", [], "x in t.toml must list at least 1, got []"),
    ("net_arch", [64] * 9, "x in t.toml must list at most 8, got [64, 64, 64, 64, 64, 64, ...]"),
    ("net_arch", [64, 0], "x[1] in t.toml must be between 1 and 4096, got 0"),
    ("lr_schedule", "cosine", "x in t.toml must be one of 'constant' or 'linear', got 'cosine'"),
    ("total_steps", 0, "x in t.toml must be between 1 and 100,000,000, got 0"),
    ("eval_parts", [], "x in t.toml must list at least 1, got []"),
])
def test_a_value_outside_its_declaration_is_refused_with_what_and_why(name, value, message):
    with pytest.raises(settings.SettingError) as caught:
        settings.check("x", name, value, "t.toml")
    assert str(caught.value) == message


def test_a_run_files_config_of_an_unknown_setting_is_refused_naming_it():
    with pytest.raises(settings.SettingError, match=r"^unknown key config\.clairvoyance \(known: n_envs, "):
        settings.train_config({"clairvoyance": 1}, "config")


def test_declaring_the_settings_imports_no_pydantic():
    code = "import sys\nimport pivotctl.presets\nprint('pydantic' in sys.modules)"
    printed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60).stdout
    assert printed.split() == ["False"]
