"""The command line as a user meets it: help, JSON output, and one clear line for bad input."""

import json
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pivotctl.cli import app

runner = CliRunner()
LEAVES = {(c.name or c.callback.__name__,): c.callback for c in app.registered_commands} | {
    (group.name, c.name or c.callback.__name__): c.callback
    for group in app.registered_groups for c in group.typer_instance.registered_commands}
"""Every command the app registers, as the words that name it (``emulate egm`` in a group), and its function."""
COMMANDS = list(LEAVES)
GROUPS = [(group.name,) for group in app.registered_groups]
HEAVY = ("torch", "stable_baselines3", "mujoco", "pybullet", "rerun", "matplotlib", "gymnasium", "onnxruntime",
         "ruckig", "pivotctl.env", "pivotctl.backends.mujoco", "numpy", "rich")
REPO = Path(__file__).resolve().parents[2]


def invoke(*args):
    return runner.invoke(app, list(args))


def python(code: str, cwd: Path) -> str:
    """What ``code`` prints, run by this interpreter in a fresh process in ``cwd``."""
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, check=True,
                          timeout=60).stdout


@pytest.mark.parametrize("command", [(), *GROUPS, *COMMANDS])
def test_every_command_has_help_with_examples(command):
    result = invoke(*command, "--help")
    assert result.exit_code == 0
    assert "Usage" in result.output
    if command in LEAVES:
        assert "Examples" in result.output and "pivotctl " + " ".join(command) in result.output


@pytest.mark.parametrize("command", COMMANDS)
def test_help_shows_flags_without_a_type_and_examples_unwrapped_at_80_columns(command):
    output = runner.invoke(app, [*command, "--help"], env={"COLUMNS": "80"}).output
    assert "<bool>" not in output and "--json <" not in output
    examples = [line.strip() for line in LEAVES[command].__doc__.split("Examples:")[1].splitlines()
                if line.strip().startswith("pivotctl ")]
    assert examples and all(line in output for line in examples)


def test_help_of_every_command_loads_no_simulator_torch_rerun_numpy_or_rich(tmp_path):
    code = f"""
import sys
from pivotctl.cli import app
for command in {[[]] + [list(c) for c in GROUPS + COMMANDS]!r}:
    try:
        app([*command, "--help"], standalone_mode=False)
    except SystemExit:
        pass
print("loaded:", *(name for name in {HEAVY!r} if name in sys.modules))
"""
    printed = python(code, tmp_path)
    assert printed.count("Usage") == len(COMMANDS) + len(GROUPS) + 1
    assert printed.splitlines()[-1] == "loaded:"


def test_pivotctl_is_the_only_import_name_the_project_installs(tmp_path):
    assert metadata.distribution("pivotctl").read_text("top_level.txt").split() == ["pivotctl"]
    code = """
import importlib.util
import pivotctl.backends.pybullet, pivotctl.robots.smoother
print(pivotctl.backends.__file__, pivotctl.robots.__file__)
for name in ("backends", "robots"):
    spec = importlib.util.find_spec(name)
    print(spec.origin if spec else "-")
"""
    backends, robots, *others = python(code, tmp_path).split()
    assert Path(backends) == REPO / "backends" / "__init__.py" and Path(robots) == REPO / "robots" / "__init__.py"
    assert all(other == "-" or not other.startswith(str(REPO)) for other in others), others


def test_info_json_lists_scene_parts_backends_and_versions():
    result = invoke("info", "--json")
    assert result.exit_code == 0
    report = json.loads(result.stdout)
    assert set(report["scene"]["parts"]) == {"1", "2", "3"}
    assert "mujoco" in report["backends"]
    assert report["versions"]["mujoco"] != "not installed"
    assert report["env_id"] == "pivotctl/Pivot-v0"


def test_info_prints_tables():
    result = invoke("info")
    assert result.exit_code == 0 and "gripper" in result.output and "0.82" in result.output


def test_rollout_json_reports_error_steps_success_and_drop():
    result = invoke("rollout", "--controller", "scripted", "--target", "25", "--backend", "mujoco", "--json")
    assert result.exit_code == 0
    report = json.loads(result.stdout)
    assert report["success"] is True and report["dropped"] is False
    assert abs(report["final_error"]) < 3.0 and 120 <= report["steps"] < 4000


def test_rollout_on_defaults_pivots_part_1_to_30_deg_in_mujoco_with_the_scripted_baseline():
    """The quick start's command: what README.md says it does."""
    report = json.loads(invoke("rollout", "--json").stdout)
    assert (report["controller"], report["backend"], report["part"], report["target"]) == ("scripted", "mujoco", "1", 30.0)
    assert report["success"] is True


def test_rollout_prints_a_table():
    result = invoke("rollout", "--target", "-10", "--part", "2")
    assert result.exit_code == 0 and "final_error" in result.output


@pytest.mark.parametrize(("args", "message"), [
    (["rollout", "--target", "5", "--backend", "gazebo"], "unknown backend 'gazebo'"),
    (["rollout", "--target", "5", "--part", "9"], "unknown part '9'"),
    (["rollout", "--target", "55"], "outside the target range"),
    (["rollout", "--target", "5", "--controller", "magic"], "unknown controller 'magic'"),
    (["rollout", "--target", "5", "--scene", "missing.toml"], "does not exist"),
])
def test_bad_input_gets_one_line_and_exit_code_2(args, message):
    result = invoke(*args)
    assert result.exit_code == 2
    assert message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert "Traceback" not in result.output


@pytest.mark.parametrize(("toml", "message"), [
    ("[gripper\nkp = 1\n", "malformed TOML"),
    ("[gripper]\nkp = -1.0\n", "must be above 0 and at most 1e"),
    ("[task]\ntarget_min_deg = -80.0\n", "within the joint limit"),
    ("[gripper]\ngrip = 1.0\n", "unknown key gripper.grip"),
])
@pytest.mark.parametrize("command", [["info"], ["rollout", "--target", "5"]])
def test_bad_scene_toml_gets_one_line_and_exit_code_2(tmp_path, toml, message, command):
    path = tmp_path / "cell.toml"
    path.write_text(toml)
    result = invoke(*command, "--scene", str(path))
    assert result.exit_code == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert "Traceback" not in result.output


def test_scene_file_changes_what_rollout_simulates(tmp_path):
    path = tmp_path / "cell.toml"
    path.write_text("[parts.4]\nlength = 0.15\nwidth = 0.09\nthickness = 0.004\nmass = 0.45\n")
    result = invoke("rollout", "--target", "10", "--part", "4", "--scene", str(path), "--json")
    assert result.exit_code == 0 and json.loads(result.stdout)["part"] == "4"


@pytest.mark.parametrize(("args", "message"), [
    (["rollout", "--target", "abc"], "Invalid value for '--target'"),
    (["rollout", "--bogus"], "No such option: --bogus"),
    (["nosuch"], "No such command 'nosuch'"),
])
def test_usage_errors_from_the_console_script_are_one_line_too(args, message):
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-m", "pivotctl", *args], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.stderr


def test_rollout_names_the_cell_its_controller_believes(tmp_path):
    (tmp_path / "nominal.toml").write_text("")
    for extra, named in (([], "oracle (the evaluated cell)"), (["--controller-scene", str(tmp_path / "nominal.toml")],
                                                               str(tmp_path / "nominal.toml"))):
        result = runner.invoke(app, ["rollout", "--target", "10", *extra, "--json"])
        assert result.exit_code == 0 and json.loads(result.stdout)["controller_scene"] == named


def test_version_prints_the_installed_version_and_exits_0():
    result = subprocess.run([sys.executable, "-m", "pivotctl", "--version"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and result.stderr == ""
    assert result.stdout == f"pivotctl {metadata.version('pivotctl')}\n"


def test_a_ctrl_c_that_a_command_does_not_handle_ends_in_one_line_and_exit_130(monkeypatch):
    from pivotctl.commands import info

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(info, "versions", interrupted)
    result = runner.invoke(app, ["info"])
    assert result.exit_code == 130 and result.stderr == "pivotctl: interrupted\n"
