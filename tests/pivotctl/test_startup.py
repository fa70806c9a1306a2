"""The command line's own start stays light: ``pivotctl --help``, and a refusal of an option that its checks alone
decide, load neither numpy nor rich nor the modules behind the choices their helps name (the scripted controller,
the policy interface, the simulators' registry, the scene, the presets); the choices are read as a help is shown.

Each case runs in a fresh process, which records the modules it imported as it exits (the probe of
``tests/pivotctl/test_refusals.py``, whose corpus checks the heavy modules of every refusal).
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pivotctl import specs
from pivotctl.cli import app
from pivotctl.commands.common import CHOICES
from pivotctl.presets import PRESETS

runner = CliRunner()
REPO = Path(__file__).resolve().parents[2]
PROBE = REPO / "tests" / "probe.py"
"""Runs a command line in a fresh process and writes the modules it imported."""
BEHIND_THE_CHOICES = ("pivotctl.scripted", "pivotctl.interface", "pivotctl.backends", "pivotctl.scene", "pivotctl.presets")
"""The modules the helps' choices come from (controllers, observation modes, backends and actuators, presets)."""


def loaded(words: list[str], tmp_path: Path) -> tuple[subprocess.CompletedProcess, set[str]]:
    """The finished ``pivotctl`` of ``words`` in a fresh process, and the modules it had imported."""
    modules = tmp_path / "modules.json"
    result = subprocess.run([sys.executable, str(PROBE), json.dumps(words), str(modules)], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    return result, set(json.loads(modules.read_text()))


def test_the_list_of_commands_loads_no_numpy_rich_or_module_behind_the_choices(tmp_path):
    result, modules = loaded(["--help"], tmp_path)
    assert result.returncode == 0 and "Commands" in result.stdout, result.stderr
    assert sorted(modules & {"numpy", "rich", "pydantic", "importlib.metadata", *BEHIND_THE_CHOICES}) == []


@pytest.mark.parametrize("words", [["train", "--steps", "-5"], ["plot", "nothere"],
                                   ["eval", "--runs", "0"], ["eval", "--targets", "x"],
                                   ["deploy", "examples/policy-deploy", "--driver", "nope"]])
def test_a_refusal_of_an_option_loads_no_numpy_rich_or_module_behind_the_choices(words, tmp_path):
    result, modules = loaded(words, tmp_path)
    assert result.returncode == 2 and result.stderr.startswith("pivotctl: error: "), result.stderr
    assert sorted(modules & {"numpy", "rich", *BEHIND_THE_CHOICES}) == []


def test_an_unknown_preset_is_refused_from_the_presets_alone(tmp_path):
    result, modules = loaded(["train", "--preset", "nope"], tmp_path)
    assert result.returncode == 2 and "unknown preset 'nope'" in result.stderr, result.stderr
    assert "pivotctl.presets" in modules and sorted(modules & {"numpy", "rich", "pivotctl.runs"}) == []


def test_the_observation_modes_are_named_without_numpy(tmp_path):
    code = "import sys\nfrom pivotctl import specs\nprint(*specs.observation_modes(), 'numpy' in sys.modules)"
    printed = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True,
                             timeout=60).stdout.split()
    assert printed == [*specs.observation_modes(), "False"]


@pytest.mark.parametrize("command", [["train"], ["eval"], ["rollout"], ["deploy"], ["emulate", "egm"]])
def test_every_choice_a_help_names_is_filled_in(command):
    output = " ".join(runner.invoke(app, [*command, "--help"], env={"COLUMNS": "200"}).output.split())
    assert not [field for field in CHOICES if field in output], output
    assert ", ".join(specs.backend_names()) in output
    if command[0] in ("train", "eval"):
        assert " or ".join(specs.actuators()) in output and ", ".join(specs.observation_modes()) in output
    if command[0] == "train":
        assert ", ".join(PRESETS) in output
