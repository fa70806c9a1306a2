"""pivotctl train: short real runs of PPO write every artifact, resume, reproduce and stop cleanly."""

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from pivotctl import runs
from pivotctl.cli import app
from pivotctl.policy import load_policy
from pivotctl.train import _vec_env, resume_settings

runner = CliRunner()


def train(*args):
    return runner.invoke(app, ["train", "--preset", "smoke", *args])


def episodes(run_dir):
    with (run_dir / runs.EPISODES).open() as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "run"
    result = train("--out", str(out), "--json")
    assert result.exit_code == 0, result.output
    return out


def test_a_short_run_writes_every_artifact(run_dir):
    for name in (runs.RUN_FILE, runs.POLICY, runs.BEST, runs.EPISODES, runs.EVALUATIONS, runs.REWARD_CURVE):
        assert (run_dir / name).is_file(), name
    assert runs.latest_checkpoint(run_dir)[0] >= 2048
    assert any((run_dir / runs.TENSORBOARD).rglob("events.out.tfevents.*"))
    run = runs.read_run_file(run_dir)
    assert run["steps_done"] >= 2048 and run["status"] == "finished"
    assert run["env"]["part"] == "1" and run["env"]["actuator"] == "position"
    assert run["contract"]["observation_size"] == 8 and run["contract"]["control_dt"] == 0.01
    assert run["seed"] == 0 and run["versions"]["stable-baselines3"] and "train" in run["command"]
    rows = episodes(run_dir)
    assert rows and set(rows[0]) == {"step", "return", "length", "success", "final_error", "target"}
    with (run_dir / runs.EVALUATIONS).open() as f:
        evals = list(csv.DictReader(f))
    assert evals and all(int(e["episodes"]) >= 9 for e in evals)  # nine targets or more


def test_the_trained_policy_loads_and_acts(run_dir):
    policy = load_policy(run_dir)
    env = policy.spec.make()
    obs, _ = env.reset(seed=1, options={"target": 20.0})
    action = policy.act(obs)
    assert action.shape == (2,) and np.isfinite(action).all() and np.all(np.abs(action) <= 1.0)
    env.step(action)
    assert load_policy(run_dir / runs.BEST).act(obs).shape == (2,)


def test_resume_continues_from_the_saved_step_count(run_dir, tmp_path):
    before = runs.read_run_file(run_dir)["steps_done"]
    with (run_dir / runs.EPISODES).open("a") as f:  # as if the run had logged past its last checkpoint
        f.write(f"{before + 999_999},-1.0,1,0,0.0,0.0\n")
    result = runner.invoke(app, ["train", "--resume", str(run_dir), "--steps", str(before + 1024), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["steps_done"] >= before + 1024
    steps = [int(r["step"]) for r in episodes(run_dir)]
    assert steps == sorted(steps) and steps[-1] > before  # the episode log goes on, in order
    run = runs.read_run_file(run_dir)
    assert run["steps_done"] == report["steps_done"]
    assert run["command"][:2] == ["pivotctl", "train"] and "--resume" not in run["command"]
    resumed = run["resumes"][-1]
    assert resumed[:2] == ["pivotctl", "train"] and {"--resume", "--steps", "--json"} <= set(resumed)
    assert "--actuator" not in resumed  # only what was given; the rest comes from the run


def test_resume_refuses_options_that_the_run_fixes(run_dir):
    result = runner.invoke(app, ["train", "--resume", str(run_dir), "--actuator", "torque"])
    assert result.exit_code == 2 and "drop --actuator" in result.stderr


def test_an_error_during_training_checkpoints_and_reports_one_line(tmp_path, monkeypatch):
    from pivotctl.env import PivotEnv

    step = PivotEnv.step

    def failing_step(self, action):
        if self._steps >= 300:
            raise RuntimeError("simulator exploded")
        return step(self, action)

    monkeypatch.setattr(PivotEnv, "step", failing_step)
    out = tmp_path / "failed"
    result = train("--out", str(out))
    assert result.exit_code == 1
    assert "simulator exploded" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    run = runs.read_run_file(out)
    assert run["status"] == "failed" and runs.latest_checkpoint(out)[0] == run["steps_done"] > 0


def test_the_same_seed_with_one_env_gives_identical_first_rollouts(tmp_path):
    for name in ("a", "b"):
        assert train("--envs", "1", "--steps", "512", "--seed", "3", "--out", str(tmp_path / name)).exit_code == 0
    a, b = episodes(tmp_path / "a"), episodes(tmp_path / "b")
    assert a and [(r["return"], r["length"]) for r in a] == [(r["return"], r["length"]) for r in b]
    pa = load_policy(tmp_path / "a").model.policy.state_dict()
    pb = load_policy(tmp_path / "b").model.policy.state_dict()
    assert all(torch.equal(pa[k], pb[k]) for k in pa)


def test_sigint_leaves_a_checkpoint_that_loads_and_resumes(tmp_path):
    out = tmp_path / "interrupted"
    env = os.environ | {"PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "pivotctl", "train", "--preset", "smoke", "--steps", "1000000",
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    deadline = time.time() + 120
    while not ((out / runs.EPISODES).is_file() and len(episodes(out)) >= 3) and time.time() < deadline:
        time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err.decode()
    run = runs.read_run_file(out)
    assert run["status"] == "interrupted" and 0 < run["steps_done"] < 1_000_000
    steps, checkpoint = runs.latest_checkpoint(out)
    assert steps == run["steps_done"]
    load_policy(checkpoint)  # loadable
    result = runner.invoke(app, ["train", "--resume", str(out), "--steps", str(steps + 512), "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["steps_done"] >= steps + 512


def test_plot_refuses_an_output_it_cannot_write(run_dir, tmp_path):
    for out in (tmp_path / "missing" / "fig.png", tmp_path / "fig.txt"):
        result = runner.invoke(app, ["plot", str(run_dir), "--out", str(out)])
        assert result.exit_code == 2 and len(result.stderr.strip().splitlines()) == 1


def test_plot_compares_runs_on_one_figure(run_dir, tmp_path):
    out = tmp_path / "fig2.png"
    result = runner.invoke(app, ["plot", str(run_dir), str(run_dir), "--label", "a", "--label", "b", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 10_000


@pytest.mark.parametrize(("args", "message"), [
    (["--steps", "0"], "--steps must be a positive whole number"),
    (["--preset", "turbo"], "unknown preset 'turbo'"),
    (["--actuator", "hydraulic"], "unknown actuator 'hydraulic'"),
    (["--out", "/proc/pivotctl-run"], "cannot write to /proc/pivotctl-run"),
])
def test_bad_training_input_gets_one_line_and_exit_code_2(args, message):
    result = runner.invoke(app, ["train", *args])
    assert result.exit_code == 2 and message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_resuming_a_folder_that_is_not_a_run_is_refused(tmp_path):
    result = runner.invoke(app, ["train", "--resume", str(tmp_path)])
    assert result.exit_code == 2 and "is not a pivotctl run" in result.stderr


def test_an_existing_run_is_not_overwritten(run_dir):
    result = train("--out", str(run_dir))
    assert result.exit_code == 2 and "already holds a run" in result.stderr


def test_rolling_mean_averages_the_last_window():
    from pivotctl.plots import rolling_mean

    assert rolling_mean(np.array([1.0, 3.0, 5.0, 7.0]), window=2).tolist() == [1.0, 2.0, 4.0, 6.0]


EXAMPLE = Path(__file__).parents[2] / "examples" / "policy-position-part1"


def test_the_committed_example_policy_was_made_by_pivotctl_train():
    policy = load_policy(EXAMPLE)
    assert policy.run["env"]["actuator"] == "position" and policy.run["env"]["part"] == "1"
    assert policy.run["command"][:2] == ["pivotctl", "train"] and policy.run["seed"] == 0


def test_the_committed_example_policy_beats_the_scripted_baseline_on_the_fixed_targets():
    """Two runs per fixed target: success at least the scripted baseline's, and no slower."""
    from pivotctl.evaluation import Summary, evaluate
    from pivotctl.presets import EVAL_TARGETS
    from pivotctl.rollout import rollout
    from pivotctl.scripted import ScriptedController

    policy = load_policy(EXAMPLE)
    learned = Summary.of(evaluate(policy.spec.make, policy.act_batch, EVAL_TARGETS, 2, seed=30_000))
    env = policy.spec.make()
    scripted = ScriptedController(env.scene)
    jobs = [t for t in EVAL_TARGETS for _ in range(2)]
    baseline = Summary.of([rollout(env, scripted, t, seed=30_000 + i) for i, t in enumerate(jobs)])
    assert learned.success_rate >= 0.95 and learned.success_rate >= baseline.success_rate
    assert learned.mean_steps_to_success <= baseline.mean_steps_to_success + 2


def test_the_periodic_evaluation_can_cover_several_parts(tmp_path):
    out = tmp_path / "run"
    result = train("--out", str(out), "--eval-parts", "1,2", "--json")
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader((out / runs.EVALUATIONS).open()))
    assert {int(r["episodes"]) for r in rows} == {2 * 9}  # the smoke preset's 1 run x 9 targets, on each part
    assert json.loads((out / runs.RUN_FILE).read_text())["config"]["eval_parts"] == ["1", "2"]
    assert train("--out", str(tmp_path / "bad"), "--eval-parts", "1,9").exit_code == 2


def test_training_across_backends_spreads_the_envs_over_them(tmp_path):
    out = tmp_path / "run"
    result = train("--out", str(out), "--backend", "mujoco,pybullet", "--envs", "4", "--json")
    assert result.exit_code == 0, result.output
    run = json.loads((out / runs.RUN_FILE).read_text())
    assert run["config"]["train_backends"] == ["mujoco", "pybullet"] and run["env"]["backend"] == "mujoco"
    spec, _, config, seed = resume_settings(out)
    venv = _vec_env(spec, config, seed)
    assert [type(env.unwrapped.sim).__name__ for env in venv.envs] == ["MujocoBackend", "PybulletBackend"] * 2
    venv.close()
    bad = train("--out", str(tmp_path / "bad"), "--backend", "mujoco,gazebo")
    assert bad.exit_code == 2 and "unknown backend 'gazebo'" in bad.stderr


RANDOMIZED = Path(__file__).parents[2] / "examples" / "policy-randomized"


def test_the_randomized_example_was_made_by_pivotctl_train_with_randomization():
    policy = load_policy(RANDOMIZED)
    assert policy.run["command"][:4] == ["pivotctl", "train", "--preset", "randomized"]
    assert policy.run["env"]["observation"] == "part" and policy.run["config"]["demo_anchor"] > 0
    assert policy.run["env"]["scene"]["randomize"]["part_mass"] == [0.4, 1.6]


@pytest.mark.parametrize(("backend", "part"), [("mujoco", "2"), ("mujoco", "3"), ("pybullet", "2")])
def test_the_randomized_example_pivots_the_parts_the_paper_faithful_one_fails_on(backend, part):
    """+-30 and +-40 deg, where the policy trained on part 1 alone drops the part or stops short."""
    from pivotctl.evaluation import Summary, evaluate

    def success(path: Path) -> float:
        policy = load_policy(path)
        spec = dataclasses.replace(policy.spec, part=part, backend=backend)
        return Summary.of(evaluate(spec.make, policy.act_batch, (-40.0, -30.0, 30.0, 40.0), 2, seed=40_000)).success_rate

    assert success(RANDOMIZED) >= 0.875 > success(EXAMPLE)


def test_the_randomized_example_holds_on_a_part_it_never_saw():
    """Part 4 of examples/part4.toml (150 x 90 x 4 mm, 0.45 kg), in MuJoCo, 2 runs per fixed target."""
    from pivotctl.evaluation import Summary, evaluate
    from pivotctl.presets import EVAL_TARGETS
    from pivotctl.scene import load_scene, scene_to_dict

    held_out = scene_to_dict(load_scene(Path(__file__).parents[2] / "examples" / "part4.toml"))

    def success(path: Path) -> float:
        policy = load_policy(path)
        spec = dataclasses.replace(policy.spec, scene=held_out, part="4")
        return Summary.of(evaluate(spec.make, policy.act_batch, EVAL_TARGETS, 2, seed=40_000)).success_rate

    assert success(RANDOMIZED) >= 0.9 > success(EXAMPLE)
