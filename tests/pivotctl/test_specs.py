"""The typed env spec: a Scene inside, tables only in files, one resolve_spec for every command, each rule once."""

import dataclasses
import json
import re
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pivotctl import interface, runs, specs
from pivotctl.cli import app
from pivotctl.policy import load_policy
from pivotctl.presets import PRESETS, TrainConfig
from pivotctl.robots import DRIVERS
from pivotctl.robots.limits import load_limits
from pivotctl.scene import Scene, load_scene, scene_to_dict
from pivotctl.specs import Overrides, SpecError, check_spec, resolve_spec

runner = CliRunner()
ROOT = Path(__file__).parents[2]
EXAMPLES = ROOT / "examples"
POSITION, DEPLOY = EXAMPLES / "policy-position-part1", EXAMPLES / "policy-deploy"
RUCKIG_ON_TORQUE = "ruckig smoothing shapes position setpoints; it needs the position actuator"


@pytest.mark.parametrize("policy", sorted([*EXAMPLES.glob("policy-*"), *EXAMPLES.glob("policy-*/export")]),
                         ids=lambda p: str(p.relative_to(EXAMPLES)))
def test_every_example_policy_reads_into_a_spec_that_holds_a_scene(policy):
    spec = load_policy(policy).spec
    assert isinstance(spec.scene, Scene) and spec.part in spec.scene.parts


def test_a_run_file_holds_the_scene_as_tables_and_reads_back_the_same_spec(tmp_path):
    spec = resolve_spec(None, Overrides(scene=EXAMPLES / "randomized.toml", part="2", smoothing="ruckig"))
    runs.write_run_file(tmp_path, spec, "smoke", TrainConfig(), 0, 0, "running", ["pivotctl", "train"], [])
    written = json.loads((tmp_path / runs.RUN_FILE).read_text())
    assert written["env"]["scene"] == json.loads(json.dumps(scene_to_dict(load_scene(EXAMPLES / "randomized.toml"))))
    assert runs.env_spec(runs.read_run_file(tmp_path)) == dataclasses.replace(spec, target_range=[-40.0, 40.0])


def test_with_no_overrides_a_policy_keeps_its_env_and_no_policy_gets_the_default():
    trained = load_policy(DEPLOY).spec
    assert resolve_spec(trained) == trained
    assert resolve_spec(None) == runs.EnvSpec(scene=load_scene())


def test_overrides_replace_what_they_name_and_keep_the_rest():
    trained = load_policy(DEPLOY).spec
    spec = resolve_spec(trained, Overrides(scene=EXAMPLES / "part4.toml", part="4", backend="pybullet"))
    assert (spec.scene, spec.part, spec.backend) == (load_scene(EXAMPLES / "part4.toml"), "4", "pybullet")
    assert (spec.observation, spec.actuator, spec.smoothing) == (trained.observation, trained.actuator, trained.smoothing)


def test_smoothing_is_replaced_when_asked_for_or_when_a_robot_file_is_given(tmp_path):
    robot = tmp_path / "robot.toml"
    robot.write_text("[R]\nmax_velocity = 1.0\n")
    trained = load_policy(DEPLOY).spec
    assert resolve_spec(trained, Overrides(smoothing="none")).smoothing is None
    with_robot = resolve_spec(trained, Overrides(robot=robot)).smoothing
    assert with_robot == load_limits(robot, trained.scene).to_dict() != trained.smoothing
    with pytest.raises(SpecError, match="ruckig smoothing, and smoothing is none: choose ruckig or give no robot file"):
        resolve_spec(None, Overrides(smoothing="none", robot=robot))


@pytest.mark.parametrize(("overrides", "message"), [
    (Overrides(backend="gazebo"), "unknown backend 'gazebo'; choose from mujoco, pybullet"),
    (Overrides(actuator="hydraulic"), "unknown actuator 'hydraulic'; choose from position, torque"),
    (Overrides(observation="psychic"), "unknown observation 'psychic'; choose from paper, full, part, command, integral"),
    (Overrides(smoothing="bezier"), "unknown smoothing 'bezier'; choose from none, ruckig"),
    (Overrides(part="9"), "unknown part '9'; the scene has parts 1, 2, 3"),
    (Overrides(parts=("1", "7")), "unknown part '7'; the scene has parts 1, 2, 3"),
    (Overrides(actuator="torque", smoothing="ruckig"), RUCKIG_ON_TORQUE),
])
def test_a_spec_that_breaks_a_rule_is_refused_naming_it(overrides, message):
    with pytest.raises(SpecError, match=f"^{re.escape(message)}$"):
        resolve_spec(None, overrides)


def test_a_run_file_is_held_to_the_same_rules_as_a_command(tmp_path):
    shutil.copy(DEPLOY / runs.RUN_FILE, tmp_path / runs.RUN_FILE)
    run = runs.read_run_file(tmp_path)
    run["env"]["actuator"] = "torque"
    with pytest.raises(runs.RunError, match=f"the run file's env is not valid: {re.escape(RUCKIG_ON_TORQUE)}"):
        runs.env_spec(run)


def test_an_observation_mode_registered_later_is_a_choice_at_once():
    interface.register(interface.find_mode("full").extend("full-again"))
    try:
        assert "full-again" in specs.observation_modes()
        assert resolve_spec(None, Overrides(observation="full-again")).observation == "full-again"
    finally:
        interface.unregister("full-again")
    assert "full-again" not in specs.observation_modes()


@pytest.fixture
def spy(monkeypatch):
    """Each spec resolve_spec gives, with the checks of a spec made while it resolved; resolve_spec then
    refuses with a message of its own, so that each command shows it went through resolve_spec."""
    resolved, checks = [], []

    def check(spec: runs.EnvSpec) -> None:
        checks.append(spec)
        check_spec(spec)

    def resolve(*args: object) -> runs.EnvSpec:
        checks.clear()
        spec = resolve_spec(*args)
        resolved.append((spec, list(checks)))
        raise SpecError("resolved by pivotctl.specs")

    monkeypatch.setattr(specs, "check_spec", check)
    monkeypatch.setattr(specs, "resolve_spec", resolve)
    return resolved


def tune_file(folder: Path) -> Path:
    path = folder / "tune.toml"
    path.write_text('preset = "smoke"\nsteps = 1024\n[env]\npart = "2"\n[search]\nseed = [0]\n')
    return path


COMMANDS = {
    "rollout": ["rollout", "--target", "10"],
    "rollout a policy": ["rollout", str(DEPLOY), "--target", "10"],
    "eval": ["eval", "--controller", "scripted", "--targets", "0", "--runs", "1"],
    "eval a policy": ["eval", str(POSITION), "--targets", "0", "--runs", "1"],
    "train": ["train", "--steps", "1024", "--out", "{tmp}/run"],
    "deploy": ["deploy", str(DEPLOY / "export")],
    "emulate": ["emulate", "egm", "--runs", "1"],
    "tune": ["tune", "{tmp}/tune.toml", "--out", "{tmp}/exp"],
}


@pytest.mark.parametrize("command", COMMANDS.values(), ids=COMMANDS.keys())
def test_every_command_resolves_its_spec_through_resolve_spec_once(command, spy, tmp_path):
    tune_file(tmp_path)
    result = runner.invoke(app, [word.format(tmp=tmp_path) for word in command])
    assert result.exit_code == 2, result.output
    assert result.stderr.strip().endswith("resolved by pivotctl.specs"), result.stderr
    [(spec, checks)] = spy
    assert isinstance(spec.scene, Scene) and checks == [spec]
    assert not (tmp_path / "run").exists() and not (tmp_path / "exp").exists()


def test_the_ruckig_torque_refusal_is_one_message_from_one_place(tmp_path):
    (tmp_path / "tune.toml").write_text('preset = "scratch"\nsteps = 1024\n[env]\nactuator = "torque"\n'
                                        'smoothing = "ruckig"\n[search]\nseed = [0]\n')
    refusals = {
        "train": runner.invoke(app, ["train", "--smoothing", "ruckig", "--actuator", "torque", "--out", str(tmp_path / "r")]),
        "eval": runner.invoke(app, ["eval", str(DEPLOY), "--actuator", "torque", "--ignore-contract"]),
        "tune": runner.invoke(app, ["tune", str(tmp_path / "tune.toml"), "--out", str(tmp_path / "exp")]),
    }
    for name, result in refusals.items():
        assert result.exit_code == 2, (name, result.output)
        assert result.stderr.strip().endswith(RUCKIG_ON_TORQUE), (name, result.stderr)
    sources = [path for path in (ROOT / "pivotctl").rglob("*.py") if "shapes position setpoints" in path.read_text()]
    assert sources == [ROOT / "pivotctl" / "specs.py"]


def test_demonstrations_on_the_torque_actuator_are_one_refusal_from_one_place(tmp_path):
    (tmp_path / "tune.toml").write_text('preset = "default"\nsteps = 1024\n[env]\nactuator = "torque"\n'
                                        '[search]\nseed = [0]\n')
    refusals = {
        "train": runner.invoke(app, ["train", "--actuator", "torque", "--steps", "1024", "--out", str(tmp_path / "r")]),
        "tune": runner.invoke(app, ["tune", str(tmp_path / "tune.toml"), "--out", str(tmp_path / "exp")]),
    }
    for name, result in refusals.items():
        assert result.exit_code == 2, (name, result.output)
        assert "demos = 180 need the scripted teacher, which sets positions: for the torque actuator give demos = 0" \
            in result.stderr, (name, result.stderr)
    assert not (tmp_path / "r").exists() and not (tmp_path / "exp").exists()
    sources = [path for path in (ROOT / "pivotctl").rglob("*.py") if "need the scripted teacher" in path.read_text()]
    assert sources == [ROOT / "pivotctl" / "specs.py"]


@pytest.mark.parametrize(("command", "option", "choices"), [
    (["train"], "--observation", lambda: interface.mode_names()),
    (["eval"], "--observation", lambda: interface.mode_names()),
    (["train"], "--preset", lambda: tuple(PRESETS)),
    (["deploy"], "--driver", lambda: DRIVERS),
    (["eval"], "--backend", lambda: specs.backend_names()),
    (["rollout"], "--backend", lambda: specs.backend_names()),
])
def test_the_help_lists_the_choices_the_code_has(command, option, choices):
    output = runner.invoke(app, [*command, "--help"], env={"COLUMNS": "200"}).output
    line = " ".join(output.split())
    assert option in line and ", ".join(choices()) in line, line


def test_a_target_that_is_no_number_is_refused_as_such_not_as_out_of_range():
    with pytest.raises(SpecError, match="target must be a number of degrees, got nan"):
        specs.check_target(resolve_spec(None, Overrides()), float("nan"))
    with pytest.raises(SpecError, match="outside the target range"):
        specs.check_target(resolve_spec(None, Overrides()), 500.0)


def test_a_run_folder_that_does_not_exist_is_said_to_not_exist(tmp_path):
    with pytest.raises(runs.RunError, match=f"^{re.escape(str(tmp_path / 'nothere'))} does not exist$"):
        runs.read_run_file(tmp_path / "nothere")
    with pytest.raises(runs.RunError, match="is not a pivotctl run"):
        runs.read_run_file(tmp_path)


@pytest.mark.parametrize(("change", "message"), [
    (lambda run: run["env"].update(bogus=1), "unknown key 'bogus' in env (known: actuator, backend, init_noise"),
    (lambda run: run["env"].pop("scene"), "env has no scene"),
    (lambda run: run.pop("env"), "it has no env"),
])
def test_a_run_files_env_that_is_not_an_envs_is_refused_in_its_own_words(change, message):
    run = json.loads((Path(__file__).parents[2] / "examples" / "policy-deploy" / "run.json").read_text())
    change(run)
    with pytest.raises(runs.RunError, match=f"^the run file's env is not valid: {re.escape(message)}"):
        runs.env_spec(run)
