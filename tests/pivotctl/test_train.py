"""pivotctl train: short real runs of PPO write every artifact, resume, reproduce and stop cleanly."""

import base64
import csv
import dataclasses
import io
import json
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from pivotctl import runs, sb3zip
from pivotctl.callbacks import PeriodicEval
from pivotctl.cli import app
from pivotctl.commands.train import best_note
from pivotctl.policy import load_policy
from pivotctl.train import _vec_env, resume_settings

runner = CliRunner()


SHORT_EPISODES = Path(__file__).parents[1] / "short_episodes.toml"


def train(*args):
    """``pivotctl train --preset smoke`` in a cell whose episodes are short, unless ``args`` give a scene."""
    scene = [] if "--scene" in args else ["--scene", str(SHORT_EPISODES)]
    return runner.invoke(app, ["train", "--preset", "smoke", *scene, *args])


def episodes(run_dir):
    with (run_dir / runs.EPISODES).open() as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "run"
    result = train("--out", str(out), "--json")
    assert result.exit_code == 0, result.output
    return out


@pytest.mark.slow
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


@pytest.mark.slow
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


def test_resume_refuses_more_evaluations_than_the_cap_before_it_trains(run_dir):
    before = runs.read_run_file(run_dir)["steps_done"]
    result = runner.invoke(app, ["train", "--resume", str(run_dir), "--steps", str(before + 100_000), "--eval-every", "1"])
    assert result.exit_code == 2 and "--eval-every 1 makes more than 1000" in result.stderr
    assert runs.read_run_file(run_dir)["steps_done"] == before


@pytest.mark.parametrize(("key", "value", "message"), [
    ("demo_tuning", "clairvoyant",
     "config.demo_tuning must be one of 'jumping', 'smoothed' or 'tilted', got 'clairvoyant'"),
    ("demo_grip_expectile", 0.0, "config.demo_grip_expectile must be between 0.01 and 0.99, got 0.0"),
    ("demo_grip_expectile", 1.5, "config.demo_grip_expectile must be between 0.01 and 0.99, got 1.5"),
    ("demo_command_noise", [0.1], "config.demo_command_noise must be a list of 2 numbers, got [0.1]"),
    ("demo_command_noise", [0.0, -0.2], "config.demo_command_noise[1] must be between 0 and 1, got -0.2"),
    ("demo_command_noise", ["a", "b"], "config.demo_command_noise[0] must be a finite number, got 'a'"),
    ("demo_command_noise", [0.0, float("inf")], "config.demo_command_noise[1] must be a finite number, got inf"),
    ("n_envs", 10**9, "config.n_envs must be between 1 and 256, got 1000000000"),
    ("n_envs", "32", "config.n_envs must be a whole number, got '32'"),
    ("demos", -1, "config.demos must be between 0 and 100,000, got -1"),
    ("net_arch", [64] * 9, "config.net_arch must list at most 8, got [64, 64, 64, 64, 64, 64, ...]"),
    ("learning_rate", None, "config.learning_rate must be a finite number, got None"),
    ("clairvoyance", 1, "unknown key config.clairvoyance (known: n_envs,"),
    ("eval_parts", ["1", "9"], "unknown part '9'; the scene has parts"),
    ("train_backends", ["mujoco", "gazebo"], "config.train_backends names backend 'gazebo'; choose from"),
])
@pytest.mark.slow
def test_resume_refuses_a_run_file_whose_setting_a_tune_file_could_not_give(copied, key, value, message):
    run = runs.read_run_file(copied)
    run["config"][key] = value
    (copied / runs.RUN_FILE).write_text(json.dumps(run))
    result = runner.invoke(app, ["train", "--resume", str(copied), "--steps", str(run["steps_done"] + 1024)])
    assert result.exit_code == 2 and message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert "Traceback" not in result.stderr


@pytest.mark.slow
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
    said = [line for line in result.stderr.strip().splitlines() if not line.startswith("train: ")]  # not progress
    assert len(said) == 1 and "simulator exploded" in said[0] and result.stderr.strip().endswith(said[0])
    run = runs.read_run_file(out)
    assert run["status"] == "failed" and runs.latest_checkpoint(out)[0] == run["steps_done"] > 0


@pytest.mark.slow
def test_the_same_seed_with_one_env_gives_identical_first_rollouts(tmp_path):
    for name in ("a", "b"):
        assert train("--envs", "1", "--steps", "512", "--seed", "3", "--out", str(tmp_path / name)).exit_code == 0
    a, b = episodes(tmp_path / "a"), episodes(tmp_path / "b")
    assert a and [(r["return"], r["length"]) for r in a] == [(r["return"], r["length"]) for r in b]
    pa = load_policy(tmp_path / "a").module.state_dict()
    pb = load_policy(tmp_path / "b").module.state_dict()
    assert all(torch.equal(pa[k], pb[k]) for k in pa)


@pytest.mark.slow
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


@pytest.mark.slow
def test_sigint_while_collecting_demonstrations_says_nothing_was_kept(tmp_path):
    out = tmp_path / "early"
    proc = subprocess.Popen([sys.executable, "-m", "pivotctl", "train", "--steps", "4096", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # Python's own handler
    deadline = time.time() + 60
    while not out.is_dir() and time.time() < deadline:  # the folder appears, locked, as the 180 demonstrations start
        time.sleep(0.1)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    # 130, or killed by SIGINT, which a shell also reports as 130: under ``python -m`` (as here, not the
    # console script), an interrupt raised inside a string that Python exec()s (a dataclass's generated
    # __init__ in a lazy torch import, say) makes CPython end the process by SIGINT at exit even though
    # pivotctl handled it (seen once in about ten runs under load; reproduced with a three-line module).
    assert proc.returncode in (130, -signal.SIGINT), err
    said = f"pivotctl: interrupted before training began; nothing was kept ({out} holds no run)"
    assert err.strip().splitlines()[-1] == said
    assert "Traceback" not in err and not out.exists()


@pytest.mark.slow
def test_steps_that_are_not_whole_rollouts_are_announced(tmp_path):
    result = train("--steps", "1000", "--out", str(tmp_path / "r"), "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["steps_done"] == 1024
    assert "training runs to 1,024 steps rather than 1,000: PPO collects whole rollouts of 512 env steps" in result.stderr


@pytest.mark.slow
def test_an_early_stop_at_the_success_asked_for_is_announced(tmp_path):
    """The default preset starts from cloned demonstrations, evaluated before the first step."""
    result = runner.invoke(app, ["train", "--steps", "8192", "--eval-runs", "1", "--stop-at-success", "0.5",
                                 "--out", str(tmp_path / "r"), "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["stopped_early"] and report["steps_done"] < 8192 and report["latest_eval"]["success_rate"] >= 0.5
    assert f"stopped early at step {report['steps_done']:,}: the evaluation's success" in result.stderr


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


@pytest.mark.slow
def test_the_periodic_evaluation_can_cover_several_parts(tmp_path):
    out = tmp_path / "run"
    result = train("--out", str(out), "--eval-parts", "1,2", "--json")
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader((out / runs.EVALUATIONS).open()))
    assert {int(r["episodes"]) for r in rows} == {2 * 9}  # the smoke preset's 1 run x 9 targets, on each part
    assert json.loads((out / runs.RUN_FILE).read_text())["config"]["eval_parts"] == ["1", "2"]
    assert train("--out", str(tmp_path / "bad"), "--eval-parts", "1,9").exit_code == 2


@pytest.mark.slow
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
    rows = list(csv.DictReader((out / runs.EVALUATIONS).open()))
    assert {int(r["episodes"]) for r in rows} == {2 * 9}  # the periodic evaluation on each simulator
    recorded = (out / runs.RECORDINGS / f"eval_{rows[0]['step']}.rrd").read_bytes()
    assert b"/mujoco/part1/target" in recorded and b"/pybullet/part1/target" in recorded
    bad = train("--out", str(tmp_path / "bad"), "--backend", "mujoco,gazebo")
    assert bad.exit_code == 2 and "unknown backend 'gazebo'" in bad.stderr


DEPLOY = Path(__file__).parents[2] / "examples" / "policy-deploy"


def test_the_deploy_example_was_made_by_pivotctl_train_with_randomization_through_ruckig():
    policy = load_policy(DEPLOY)
    assert policy.run["command"][:4] == ["pivotctl", "train", "--preset", "deploy"]
    assert policy.run["env"]["observation"] == "integral" and policy.run["config"]["demo_anchor"] > 0
    assert policy.run["env"]["scene"]["randomize"]["part_mass"] == [0.4, 1.6]
    assert policy.spec.smoothing is not None and policy.run["config"]["train_backends"] == ["mujoco", "pybullet"]


@pytest.mark.parametrize(("backend", "part"), [("mujoco", "2"), ("mujoco", "3"), ("pybullet", "2")])
@pytest.mark.slow
def test_the_deploy_example_pivots_the_parts_the_paper_faithful_one_fails_on(backend, part):
    """+-30 and +-40 deg, where the policy trained on part 1 alone drops the part or stops short."""
    from pivotctl.evaluation import Summary, evaluate

    def success(path: Path) -> float:
        policy = load_policy(path)
        spec = dataclasses.replace(policy.spec, part=part, backend=backend)
        return Summary.of(evaluate(spec.make, policy.act_batch, (-40.0, -30.0, 30.0, 40.0), 2, seed=40_000)).success_rate

    assert success(DEPLOY) >= 0.875 > success(EXAMPLE)


@pytest.mark.slow
def test_the_deploy_example_holds_on_a_part_it_never_saw():
    """Part 4 of examples/part4.toml (150 x 90 x 4 mm, 0.45 kg), in MuJoCo, 2 runs per fixed target."""
    from pivotctl.evaluation import Summary, evaluate
    from pivotctl.presets import EVAL_TARGETS
    from pivotctl.scene import load_scene

    held_out = load_scene(Path(__file__).parents[2] / "examples" / "part4.toml")

    def success(path: Path) -> float:
        policy = load_policy(path)
        spec = dataclasses.replace(policy.spec, scene=held_out, part="4")
        return Summary.of(evaluate(spec.make, policy.act_batch, EVAL_TARGETS, 2, seed=40_000)).success_rate

    assert success(DEPLOY) >= 0.9 > success(EXAMPLE)


# Run folders: resume reads checkpoints as data, every file is written atomically, one writer at a time.

@pytest.fixture(scope="module")
def checkpointed(tmp_path_factory):
    """A smoke run checkpointed every 512 steps (512, 1024, 1536, 2048), evaluated at its end only, and
    how it wrote its files: the paths given to ``runs.atomic_write`` and to SB3's ``save``, and any
    final name that held a partial zip while a zip was being saved for it."""
    from stable_baselines3.common.base_class import BaseAlgorithm

    atomic_write, save = runs.atomic_write, BaseAlgorithm.save
    writes = SimpleNamespace(path=tmp_path_factory.mktemp("checkpointed") / "run", atomic=[], saved_to=[], partial=[])

    def recording_atomic_write(path, write):
        writes.atomic.append(Path(path))
        atomic_write(path, write)

    def recording_save(self, path, *args, **kwargs):
        path = Path(path)
        writes.saved_to.append(path)
        final = path.with_name(path.name.removesuffix(".tmp.zip") + ".zip")
        if final.exists() and not zipfile.is_zipfile(final):
            writes.partial.append(final)
        save(self, path, *args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(runs, "atomic_write", recording_atomic_write)
        patch.setattr(BaseAlgorithm, "save", recording_save)
        result = train("--out", str(writes.path), "--checkpoint-every", "512", "--eval-every", "100000")
    assert result.exit_code == 0, result.output
    return writes


@pytest.fixture
def copied(checkpointed, tmp_path):
    """A copy of the checkpointed run for one test to change."""
    return Path(shutil.copytree(checkpointed.path, tmp_path / "run"))


def resume(run_dir, *args):
    return runner.invoke(app, ["train", "--resume", str(run_dir), *args])


def same(a, b) -> bool:
    """Whether two state dicts (tensors in nested dicts and lists) are equal."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return isinstance(b, list | tuple) and len(a) == len(b) and all(map(same, a, b))
    return a == b


def state(path) -> dict:
    """The policy weights and optimizer state in an SB3 zip."""
    return {name: sb3zip.read_weights(path, name) for name in (sb3zip.POLICY_WEIGHTS, sb3zip.OPTIMIZER_STATE)}


class _WritesMarker:
    """The stand-in for the code a crafted pickle runs: unpickled, it creates the marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


def _rewrite(zip_path: Path, members: dict[str, bytes]) -> None:
    """Replace members of a zip, keeping the others."""
    with zipfile.ZipFile(zip_path) as archive:
        kept = {name: archive.read(name) for name in archive.namelist()}
    with zipfile.ZipFile(zip_path, "w") as archive:
        for name, content in (kept | members).items():
            archive.writestr(name, content)


def _poison_data(checkpoint: Path, marker: Path) -> str:
    """Give the checkpoint's ``data`` crafted serialized values, as SB3 writes them; the new data."""
    data = json.loads(zipfile.ZipFile(checkpoint).read(sb3zip.DATA))
    crafted = {":type:": "<class 'function'>", ":serialized:": base64.b64encode(pickle.dumps(_WritesMarker(marker))).decode()}
    for key in ("policy_class", "ep_info_buffer", "lr_schedule", "_last_obs"):
        data[key] = crafted
    _rewrite(checkpoint, {sb3zip.DATA: json.dumps(data)})
    return json.dumps(data)


def test_resume_runs_no_code_from_a_poisoned_checkpoint(copied, tmp_path):
    from stable_baselines3.common.save_util import json_to_data

    marker = tmp_path / "code-ran"
    found = dict(runs.checkpoints(copied))
    saved = state(found[1024])
    for checkpoint in found.values():
        data = _poison_data(checkpoint, marker)
    json_to_data(data)  # the poison is live: what PPO.load does with the data runs it
    assert marker.exists()
    marker.unlink()
    weights = io.BytesIO()
    torch.save(_WritesMarker(marker), weights)
    _rewrite(found[2048], {sb3zip.POLICY_WEIGHTS: weights.getvalue()})  # the newest: pickled "weights" too
    pickled = pickle.dumps(_WritesMarker(marker))
    runs.checkpoint_vecnormalize(copied, 1536).unlink()  # the next: its statistics only a pickle
    for steps in (1536, 1024):
        runs.checkpoint_vecnormalize(copied, steps).with_suffix(".pkl").write_bytes(pickled)
    (copied / "vecnormalize.pkl").write_bytes(pickled)
    result = resume(copied, "--steps", "1024")
    assert result.exit_code == 0, result.output
    assert not marker.exists()
    assert "skipped checkpoint pivot_2048_steps.zip: " in result.stderr
    assert "policy.pth is not a plain tensor file" in result.stderr
    assert ("skipped checkpoint pivot_1536_steps.zip: its normalization statistics are only a pickle "
            "(pivot_vecnormalize_1536_steps.pkl), and pickles are not loaded") in result.stderr
    assert f"resuming {copied} at step 1,024" in result.stderr
    assert same(state(copied / runs.POLICY), saved)


def test_a_run_whose_statistics_are_only_pickles_is_refused_in_one_line(copied, tmp_path):
    marker = tmp_path / "code-ran"
    for steps, _ in runs.checkpoints(copied):
        stats = runs.checkpoint_vecnormalize(copied, steps)
        stats.unlink()
        stats.with_suffix(".pkl").write_bytes(pickle.dumps(_WritesMarker(marker)))
    result = resume(copied)
    assert result.exit_code == 2 and len(result.stderr.strip().splitlines()) == 1
    assert "pickles are not loaded" in result.stderr and "no checkpoint of it loads" in result.stderr
    assert not marker.exists()


def test_resume_gives_the_model_the_saved_weights_optimizer_state_and_statistics(copied):
    steps, checkpoint = runs.latest_checkpoint(copied)
    saved, stats = state(checkpoint), runs.read_normalization(runs.checkpoint_vecnormalize(copied, steps))
    result = resume(copied, "--steps", str(steps), "--json")  # nothing left to learn: saved as loaded
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["steps_done"] == steps
    assert same(state(copied / runs.POLICY), saved)
    assert runs.read_normalization(copied / runs.VECNORMALIZE) == stats


def test_resume_falls_back_past_checkpoints_that_do_not_load(copied):
    found = dict(runs.checkpoints(copied))
    content = found[2048].read_bytes()
    found[2048].write_bytes(content[: len(content) // 2])  # truncated
    runs.checkpoint_vecnormalize(copied, 1536).write_text('{"format": "pivotctl-vecnormalize/1", "gamma": 0.')
    runs.checkpoint_vecnormalize(copied, 1024).unlink()
    saved = state(found[512])
    result = resume(copied, "--steps", "512", "--json")  # nothing left to learn: saved as loaded
    assert result.exit_code == 0, result.output
    skipped = [line for line in result.stderr.splitlines() if line.startswith("skipped checkpoint")]
    assert [line.split(":")[0] for line in skipped] == [f"skipped checkpoint pivot_{n}_steps.zip" for n in (2048, 1536, 1024)]
    assert "not a stable-baselines3 policy file" in skipped[0] or "not a readable zip" in skipped[0]
    assert "not a readable statistics file" in skipped[1]
    assert "pivot_vecnormalize_1024_steps.json" in skipped[2]
    assert f"resuming {copied} at step 512" in result.stderr
    assert same(state(copied / runs.POLICY), saved)
    assert max(int(r["step"]) for r in episodes(copied)) <= 512  # the log cut back to the checkpoint


@pytest.mark.slow
def test_after_resume_the_learning_rate_decays_with_the_step_count_as_before(copied):
    """A checkpoint is written during a rollout, so it holds the rate of the update after the rollout before."""
    config = resume_settings(copied)[2]
    rollout = config.n_steps * config.n_envs

    def rate(steps: int) -> float:
        return sb3zip.read_weights(runs.checkpoint_path(copied, steps), sb3zip.OPTIMIZER_STATE)["param_groups"][0]["lr"]

    def expected(steps: int, total: int) -> float:
        return config.learning_rate * (1 - (steps - 1) // rollout * rollout / total)

    assert config.lr_schedule == "linear" and rate(1024) == pytest.approx(expected(1024, config.total_steps))
    result = resume(copied, "--steps", "3000", "--checkpoint-every", "256")  # rollouts end at 2560 and 3072
    assert result.exit_code == 0, result.output
    assert rate(2816) == pytest.approx(expected(2816, 3000))
    assert rate(2816) != pytest.approx(rate(2304))  # the resumed run's own update, not the state it loaded
    assert rate(3072) == 0.0  # past the total the rate stays at zero; it does not turn negative


def test_every_checkpoint_is_written_beside_its_place_and_renamed_into_it(checkpointed):
    out = checkpointed.path
    assert checkpointed.saved_to and all(path.name.endswith(".tmp.zip") for path in checkpointed.saved_to)
    assert not checkpointed.partial
    checkpoints = list((out / runs.CHECKPOINTS).iterdir())
    assert {p.name for p in checkpoints} == {f"pivot_{n}_steps.zip" for n in (512, 1024, 1536, 2048)} | {
        f"pivot_vecnormalize_{n}_steps.json" for n in (512, 1024, 1536, 2048)}
    finals = {*checkpoints, *(out / name for name in (runs.POLICY, runs.BEST, runs.VECNORMALIZE, runs.RUN_FILE))}
    assert finals <= set(checkpointed.atomic)
    assert not list(out.rglob("*.tmp.*"))


def test_a_second_writer_and_a_resume_are_refused_while_a_run_holds_its_folder(copied):
    with runs.RunLock(copied):  # as another process would hold it (flock locks each open of the file apart)
        for result in (resume(copied), train("--out", str(copied))):
            assert result.exit_code == 2 and len(result.stderr.strip().splitlines()) == 1
            assert f"in use: process {os.getpid()} is writing to it" in result.stderr


@pytest.mark.slow
def test_a_run_killed_before_its_first_checkpoint_starts_over_in_place(tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "pivotctl", "train", "--preset", "smoke", "--steps", "1000000",
                             "--checkpoint-every", "1000000", "--eval-every", "1000000", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not ((out / runs.EPISODES).is_file() and len(episodes(out)) >= 3) and time.time() < deadline:
        time.sleep(0.5)
    second = train("--out", str(out))
    assert second.exit_code == 2 and f"process {proc.pid} is writing to it" in second.stderr
    proc.kill()
    proc.wait(timeout=60)
    assert runs.read_run_file(out)["status"] == "running" and runs.latest_checkpoint(out) is None
    assert (out / runs.LOCK).read_text().strip() == str(proc.pid)
    result = train("--out", str(out), "--steps", "512", "--eval-every", "100000")
    assert result.exit_code == 0, result.output
    assert f"took over the lock of process {proc.pid}, which is no longer running" in result.stderr
    assert "stopped before its first checkpoint; starting it over" in result.stderr
    steps = [int(r["step"]) for r in episodes(out)]
    assert steps == sorted(steps) and steps[-1] <= 512  # the killed run's log is gone (it began the same way)
    assert len(list((out / runs.TENSORBOARD).iterdir())) == 1  # one run's TensorBoard logs, not two
    assert runs.read_run_file(out)["status"] == "finished" and (out / runs.LOCK).read_text() == ""


def test_a_new_run_that_fails_before_its_first_checkpoint_leaves_no_folder(tmp_path, monkeypatch):
    import pivotctl.train

    run_files = []

    def failing(spec, run_dir, *args, **kwargs):  # the periodic evaluation's setup, after the run file is written
        run_files.append((run_dir / runs.RUN_FILE).is_file())
        raise RuntimeError("no evaluation today")

    monkeypatch.setattr(pivotctl.train, "PeriodicEval", failing)
    result = train("--out", str(tmp_path / "new" / "run"))
    assert isinstance(result.exception, RuntimeError) and run_files == [True]
    assert list(tmp_path.iterdir()) == []  # the folders it made are gone
    existing = tmp_path / "existing"
    existing.mkdir()
    (existing / "notes.txt").write_text("mine")
    assert isinstance(train("--out", str(existing)).exception, RuntimeError) and run_files == [True, True]
    assert sorted(p.name for p in existing.iterdir()) == ["notes.txt"]  # what it wrote is gone, its lock file too


@pytest.mark.parametrize(("history", "best"), [
    ([(0, 0.5, 5.0), (120_000, 0.91, 1.2), (200_704, 0.84, 2.3)], "success 91%, mean |error| 1.20 deg at step 120,000"),
    ([(1024, 0.9, 1.0), (2048, 0.9, 2.0)], "success 90%, mean |error| 1.00 deg at step 1,024"),  # success tied: error
    ([(1024, 0.7, 1.0), (2048, 0.9, 2.0), (3072, 0.9, 2.0)], None),  # best.zip is the first of equals: no better
    ([(1024, 0.5, 1.0), (2048, 0.9, 3.0)], None),
    ([], None),
])
def test_the_end_names_best_zip_only_when_an_earlier_evaluation_beat_the_last(tmp_path, history, best):
    note = best_note(tmp_path, history)
    if best is None:
        assert note is None
    else:
        assert note == f"best evaluation: {best}: use {tmp_path / runs.BEST} ({tmp_path / runs.POLICY} is the latest)"


def test_a_run_whose_best_evaluation_beat_its_last_ends_with_the_file_to_use(tmp_path, monkeypatch):
    """The end of ``pivotctl train``, as printed from the run's evaluation log, with the training itself stood in."""
    import pivotctl.train

    out = tmp_path / "run"
    scores = [(1024, 0.5, 5.0), (2048, 0.91, 1.2), (3072, 0.84, 2.3)]

    def trained(spec, preset, config, seed, run_dir, **kwargs):
        run_dir.mkdir()
        rows = [f"{step},1.0,9,{success},0.0,{error},120" for step, success, error in scores]
        (run_dir / runs.EVALUATIONS).write_text("\n".join([",".join(PeriodicEval.FIELDS), *rows]) + "\n")
        latest = {"episodes": 9, "success_rate": 0.84, "drop_rate": 0.0, "mean_abs_error": 2.3,
                  "mean_steps_to_success": 120.0}
        return pivotctl.train.TrainResult(str(run_dir), "finished", 3072, 3.0, latest, 0.91)

    monkeypatch.setattr(pivotctl.train, "train", trained)
    result = train("--out", str(out))
    assert result.exit_code == 0, result.output
    assert result.stdout.splitlines() == [
        f"finished: 3,072 steps in 3 s -> {out}", "latest evaluation: success 84%, mean |error| 2.30 deg, drops 0%",
        f"best evaluation: success 91%, mean |error| 1.20 deg at step 2,048: use {out / runs.BEST} "
        f"({out / runs.POLICY} is the latest)"]


PROGRESS = re.compile(r"train: ([\d,]+)/1,024 steps \(\d+%\), [\d,]+ steps/s, ETA \d+:\d\d:\d\d, return \S+, eval \S+")


@pytest.mark.slow
def test_on_a_log_the_progress_is_plain_lines_written_as_it_goes_and_the_end_is_said_once(tmp_path):
    out, log = tmp_path / "run", tmp_path / "train.log"
    with log.open("w") as stderr:
        proc = subprocess.Popen([sys.executable, "-m", "pivotctl", "train", "--preset", "smoke", "--scene",
                                 str(SHORT_EPISODES), "--steps", "1024", "--out", str(out)],
                                stdout=subprocess.PIPE, stderr=stderr, text=True)
        while proc.poll() is None and not PROGRESS.search(log.read_text()):
            time.sleep(0.02)
        running = proc.poll() is None  # a line in the log before the run has ended
        stdout, _ = proc.communicate(timeout=120)
    lines = log.read_text().splitlines()
    assert proc.returncode == 0 and running, lines
    progress = [line for line in lines if line.startswith("train: ")]
    assert len(progress) >= 3 and all(PROGRESS.fullmatch(line) for line in progress), lines
    done = [int(PROGRESS.fullmatch(line).group(1).replace(",", "")) for line in progress]
    assert done == sorted(set(done)) and "\x1b" not in log.read_text()  # no terminal codes in a log
    assert [line for line in stdout.splitlines() + lines if str(out) in line] == [stdout.splitlines()[0]]
    assert stdout.splitlines()[0].startswith("finished: 1,024 steps in ") and len(stdout.splitlines()) == 2
