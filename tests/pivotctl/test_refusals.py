"""Bad input is refused before any heavy module loads: each command's checks of its options and of the small
files it reads (scene, robot and tune files, a policy's run.json or policy.json) come before torch,
stable-baselines3, the simulators, Ray, rerun, onnxruntime or matplotlib are imported.

Each refusal of :data:`REFUSALS` runs in a fresh process, which records the modules it imported as it exits;
the time each takes is ``benchmarks/refusal_time.py``'s, which runs the same corpus.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pivotctl.cli import app

runner = CliRunner()
REPO = Path(__file__).resolve().parents[2]
HEAVY = frozenset({"torch", "stable_baselines3", "mujoco", "pybullet", "ray", "rerun", "onnxruntime", "onnx",
                   "matplotlib", "gymnasium", "scipy", "ruckig", "pymodbus"})
"""The top-level packages no refusal may import."""
DEPLOY, EXPORTED = "examples/policy-deploy", "examples/policy-deploy/export"
REFUSALS: dict[str, tuple[str, str]] = {
    "info: scene not TOML": ("info --scene {broken}", "malformed TOML in {broken}"),
    "info: no scene file": ("info --scene {tmp}/nothere.toml", "scene file {tmp}/nothere.toml does not exist"),
    "rollout: target out of range": ("rollout --target 500", "target 500.0 deg is outside the target range"),
    "rollout: unknown backend": ("rollout --backend nope", "unknown backend 'nope'"),
    "rollout: scene value out of range": ("rollout --scene {scene}", "arm.joint_limit_deg in {scene} must be"),
    "rollout: policy without the part": (f"rollout {EXPORTED} --part nope", "unknown part 'nope'"),
    "train: negative steps": ("train --steps -5", "--steps must be a positive whole number, got -5"),
    "train: unknown backend": ("train --backend nope", "unknown backend 'nope'; choose from"),
    "train: unknown backend in a list": ("train --backend mujoco,nope", "unknown backend 'nope'; choose from"),
    "train: scene not TOML": ("train --scene {broken}", "malformed TOML in {broken}"),
    "train: resume a folder that is no run": ("train --resume {tmp}", "{tmp} is not a pivotctl run (no run.json)"),
    "train: out holds a run": ("train --out {run}", "{run} already holds a run; continue it with --resume {run}"),
    "tune: no tune file": ("tune {tmp}/nothere.toml", "tune file {tmp}/nothere.toml does not exist"),
    "tune: tune file not TOML": ("tune {broken}", "malformed TOML in {broken}"),
    "plot: no source": ("plot {tmp}/nothere", "{tmp}/nothere does not exist"),
    "plot: --out not a PNG": (f"plot {DEPLOY} --out {{tmp}}/figure.txt", "--out must name a .png file"),
    "parity: unknown part": ("parity --part nope", "unknown part 'nope'"),
    "parity: scene not TOML": ("parity --scene {broken}", "malformed TOML in {broken}"),
    "eval: targets step backwards": (f"eval {DEPLOY} --targets 10:-10:5", "bad --targets '10:-10:5'"),
    "eval: targets beyond the joint": (f"eval {DEPLOY} --targets 100", "targets must lie within +-40.0 deg"),
    "eval: an empty item in a list": (f"eval {DEPLOY} --parts 1,,2", "--parts '1,,2' has an empty item"),
    "eval: an empty target": (f"eval {DEPLOY} --targets 10,", "--targets '10,' has an empty item"),
    "eval: a part twice": (f"eval {DEPLOY} --parts 1,2,1", "--parts '1,2,1' names '1' twice"),
    "eval: a target twice": (f"eval {DEPLOY} --targets 10,10.0", "--targets '10,10.0' names 10 twice"),
    "train: a trailing comma": ("train --backend mujoco,", "--backend 'mujoco,' has an empty item"),
    "eval: no runs": (f"eval {DEPLOY} --runs 0", "--runs must be a positive whole number, got 0"),
    "eval: unknown actuator": (f"eval {DEPLOY} --actuator nope", "unknown actuator 'nope'"),
    "eval: scene value out of range": (f"eval {EXPORTED} --scene {{scene}}", "arm.joint_limit_deg in {scene} must be"),
    "eval: no policy": ("eval {tmp}/nothere", "no policy at {tmp}/nothere"),
    "deploy: target beyond the policy's": (f"deploy {EXPORTED} --target 500", "target 500.0 deg is outside the target range"),
    "deploy: negative latency": (f"deploy {DEPLOY} --latency -1", "--latency must be zero or positive, got -1"),
    "deploy: robot file not TOML": (f"deploy {EXPORTED} --robot {{broken}}", "malformed TOML in {broken}"),
    "deploy: egm robot file not TOML": (f"deploy {EXPORTED} --driver egm --robot {{broken}}", "malformed TOML in {broken}"),
    "export: no policy": ("export {tmp}/nothere", "no policy at {tmp}/nothere"),
    "export: exported already": (f"export {EXPORTED}", "is already an exported policy"),
    "emulate egm: loss above half": ("emulate egm --loss 2", "--loss must be between 0 and 0.5, got 2.0"),
    "emulate egm: policy without the part": (f"emulate egm --policy {DEPLOY} --part nope", "unknown part 'nope'"),
    "emulate egm: robot file not TOML": ("emulate egm --robot {broken}", "malformed TOML in {broken}"),
}
"""Each bad input as its command line and a part of the one line that refuses it; ``{tmp}``, ``{broken}`` (a
file that is no TOML), ``{scene}`` (a scene with a value out of range) and ``{run}`` (a folder holding a finished
run's run file) are those of :func:`inputs`."""
PROBE = REPO / "tests" / "probe.py"
"""Runs a command line in a fresh process and writes the modules it imported (``tests/probe.py``)."""


def inputs(folder: Path) -> dict[str, str]:
    """The files the corpus names, written in ``folder``, as the values of its placeholders."""
    (folder / "broken.toml").write_text("this is = not [toml\n")
    (folder / "scene.toml").write_text("[arm]\njoint_limit_deg = -5\n")
    (folder / "run").mkdir()
    (folder / "run" / "run.json").write_bytes((REPO / DEPLOY / "run.json").read_bytes())
    return {"tmp": str(folder), "broken": str(folder / "broken.toml"), "scene": str(folder / "scene.toml"),
            "run": str(folder / "run")}


def command_line(name: str, values: dict[str, str]) -> list[str]:
    """The words of refusal ``name`` with the placeholders filled in (no path in it holds a space)."""
    return REFUSALS[name][0].format(**values).split()


@pytest.mark.slow  # a fresh interpreter per case
@pytest.mark.parametrize("name", REFUSALS)
def test_bad_input_is_refused_in_one_line_before_any_heavy_module_is_imported(name, tmp_path):
    values = inputs(tmp_path)
    modules = tmp_path / "modules.json"
    result = subprocess.run([sys.executable, str(PROBE), json.dumps(command_line(name, values)), str(modules)],
                            cwd=REPO, capture_output=True, text=True, timeout=120)
    lines = result.stderr.splitlines()
    assert result.returncode == 2, result.stderr
    assert len(lines) == 1 and lines[0].startswith("pivotctl: error: "), result.stderr
    assert REFUSALS[name][1].format(**values) in lines[0]
    assert result.stdout == ""
    assert sorted({module.split(".")[0] for module in json.loads(modules.read_text())} & HEAVY) == []


@pytest.mark.slow
def test_the_probe_sees_a_heavy_module_that_a_command_imports(tmp_path):
    """The probe records what a command imported before it ended: a deploy that runs (0.01 s on the mock) has
    loaded onnxruntime for its exported policy."""
    modules = tmp_path / "modules.json"
    words = ["deploy", EXPORTED, "--target", "10", "--duration", "0.01"]
    result = subprocess.run([sys.executable, str(PROBE), json.dumps(words), str(modules)], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode in (0, 1), result.stderr
    assert "onnxruntime" in {module.split(".")[0] for module in json.loads(modules.read_text())}


@pytest.mark.parametrize("backend", ["pybullet", "mujoco,pybullet", "all"])
def test_train_takes_the_backends_eval_takes(backend):
    """One name, a comma-separated list or ``all`` passes train's check of --backend, as eval's: the command
    goes on to be refused for its preset."""
    result = runner.invoke(app, ["train", "--backend", backend, "--preset", "nope"])
    assert result.exit_code == 2 and result.stderr.startswith("pivotctl: error: unknown preset 'nope'"), result.stderr


@pytest.mark.parametrize("backend", ["nope", "mujoco,nope", "mujoco,mujoco", "all,mujoco", ","])
def test_train_refuses_a_backend_in_the_words_of_eval(backend):
    trained = runner.invoke(app, ["train", "--backend", backend])
    evaluated = runner.invoke(app, ["eval", "--controller", "scripted", "--backend", backend])
    assert trained.exit_code == evaluated.exit_code == 2
    assert trained.stderr == evaluated.stderr and trained.stderr.startswith("pivotctl: error: ")
