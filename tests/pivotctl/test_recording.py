"""Rerun recordings: read back with Rerun's own reader, they hold the rollouts' numbers, and Rerun accepts every file."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
from rerun.chunk import RrdReader
from typer.testing import CliRunner

from pivotctl import runs
from pivotctl.cli import app
from pivotctl.env import PivotEnv
from pivotctl.presets import preset
from pivotctl.scene import load_scene
from pivotctl.scripted import ScriptedController
from pivotctl.train import train

runner = CliRunner()
ROOT = Path(__file__).parents[2]
PAPER, DEPLOY = str(ROOT / "examples" / "policy-position-part1"), str(ROOT / "examples" / "policy-deploy")


@pytest.fixture(autouse=True)
def rerun_on(monkeypatch):
    monkeypatch.delenv("RERUN", raising=False)  # RERUN=off would silently disable saving


def series(path: Path, entity: str) -> tuple[list[int], list[float]]:
    """The step index and scalar of every row logged to ``entity``, read with Rerun's reader."""
    steps, values = [], []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path == entity:
            batch = chunk.to_record_batch()
            steps += batch.column("step").to_pylist()
            values += [v[0] for v in batch.column("Scalars:scalars").to_pylist()]
    return steps, values


def entities(path: Path) -> set[str]:
    return {chunk.entity_path for chunk in RrdReader(path).stream()}


def verify(path: Path) -> None:
    result = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(path)], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_a_recorded_rollout_holds_its_trajectory_step_by_step(tmp_path):
    path = tmp_path / "pivot.rrd"
    result = runner.invoke(app, ["rollout", "--target", "25", "--seed", "2", "--record", str(path), "--json"])
    assert result.exit_code == 0, result.output
    env, controller = PivotEnv(), ScriptedController(load_scene(), "1")
    obs, info = env.reset(seed=2, options={"target": 25.0})
    controller.reset(25.0)
    angles, done = [env.sim.state().part_angle], False
    while not done:
        obs, _, terminated, truncated, info = env.step(controller.act(obs))
        angles.append(info["part_angle"])
        done = terminated or truncated
    steps, recorded = series(path, "/rollout/angles/theta_part")
    assert steps == list(range(json.loads(result.stdout)["steps"] + 1))
    assert recorded == angles
    assert {"/rollout/cell/arm", "/rollout/cell/part", "/rollout/angles/band_low", "/rollout/error",
            "/rollout/finger_opening", "/rollout/reward"} <= entities(path)
    assert RrdReader(path).blueprints()  # opens on the layout sent with it
    verify(path)


def test_a_recorded_deploy_holds_the_commanded_smoothed_and_measured_arm(tmp_path):
    path = tmp_path / "deploy.rrd"
    result = runner.invoke(app, ["deploy", DEPLOY, "--target", "20", "--record", str(path), "--json"])
    report = json.loads(result.stdout)
    for name in ("arm_commanded", "arm_smoothed", "arm_measured"):
        steps, _ = series(path, f"/deploy/angles/{name}")
        assert steps == list(range(report["control_steps"] + 1))
    commanded, smoothed = (series(path, f"/deploy/angles/{n}")[1] for n in ("arm_commanded", "arm_smoothed"))
    assert commanded != smoothed
    assert report["recording"] == str(path)
    verify(path)


@pytest.mark.parametrize("command", [["rollout", "--target", "20"], ["deploy", DEPLOY, "--target", "20"]])
def test_a_recording_command_says_where_the_file_went(tmp_path, command):
    path = tmp_path / "where.rrd"
    result = runner.invoke(app, [*command, "--record", str(path)])
    assert result.exit_code == 0, result.output
    assert f"recorded to {path} (open it with: rerun {path})" in result.stdout and path.stat().st_size > 0


@pytest.mark.slow
def test_eval_records_one_file_per_cell_with_every_kth_run(tmp_path):
    result = runner.invoke(app, ["eval", PAPER, "--targets", "-10,10", "--runs", "3", "--record", str(tmp_path),
                                 "--record-every", "2"])
    assert result.exit_code == 0, result.output
    files = sorted(tmp_path.glob("*.rrd"))
    assert [f.name for f in files] == ["mujoco-part1-target-10.rrd", "mujoco-part1-target10.rrd"]
    assert f"recorded 2 cells to {tmp_path}/" in result.stdout
    runs_recorded = {e.split("/")[5] for e in entities(files[1]) if e.startswith("/eval/mujoco/part1/target10/")}
    assert runs_recorded == {"run0", "run2"}
    for f in files:
        verify(f)


@pytest.mark.slow
def test_training_records_its_periodic_evaluations(tmp_path):
    config = dataclasses.replace(preset("smoke"), eval_runs=1)
    short_episodes = Path(__file__).parents[1] / "short_episodes.toml"  # its evaluations end sooner
    train(runs.EnvSpec(scene=load_scene(short_episodes)), "smoke", config, seed=0, run_dir=tmp_path / "run")
    recordings = sorted((tmp_path / "run" / runs.RECORDINGS).glob("eval_*.rrd"))
    assert [r.name for r in recordings] == ["eval_1024.rrd", "eval_2048.rrd"]
    targets = {e.split("/")[4] for e in entities(recordings[0]) if e.startswith("/train/step1024/part1/")}
    assert len(targets) == 9
    verify(recordings[-1])


def test_rerun_switched_off_is_refused_rather_than_silently_writing_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("RERUN", "off")
    result = runner.invoke(app, ["rollout", "--record", str(tmp_path / "x.rrd")])
    assert result.exit_code == 2 and "RERUN=off" in result.stderr and not (tmp_path / "x.rrd").exists()


def test_a_record_file_must_be_an_rrd(tmp_path):
    result = runner.invoke(app, ["rollout", "--record", str(tmp_path / "x.txt")])
    assert result.exit_code == 2 and "must name a .rrd file" in result.stderr


@pytest.mark.parametrize("command", [["rollout"], ["deploy", "examples/policy-deploy/export"]])
def test_a_record_file_that_is_there_is_refused_and_left_as_it_was(tmp_path, command):
    mine = tmp_path / "mine.rrd"
    mine.write_bytes(b"someone else's recording")
    result = runner.invoke(app, [*command, "--record", str(mine)])
    assert result.exit_code == 2 and f"--record {mine} is there; nothing is written over" in result.stderr
    assert mine.read_bytes() == b"someone else's recording"
