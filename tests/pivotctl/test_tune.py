"""pivotctl tune: a grid of real PPO trials on a real local Ray, summarised, refused when malformed, and resumed."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pivotctl import runs
from pivotctl import tune as tuning
from pivotctl.cli import app
from pivotctl.policy import load_policy

runner = CliRunner()

SMOKE = """
preset = "smoke"
steps = {steps}
[env]
scene = "short.toml"  # beside the tune file: episodes of 3 s, so that the nine of each evaluation are quick
[train]
eval_every = 512
[scheduler]
grace_period = {steps}  # ASHA's only milestone is the end: no trial is stopped early, whatever its success
[search]
"""

DEMOS = """
preset = "smoke"
steps = 1024
[env]
scene = "short.toml"
[train]
eval_every = 512
demo_epochs = 30
log_std_init = [-3.0, -4.5]
[scheduler]
grace_period = 512  # ASHA's milestones: 512 and 1024 env steps
[search]
demos = [20, 0]  # imitation of 20 scripted episodes pivots far better than PPO's first 512 steps
seed = [0, 1]
"""
"""Four trials on two CPUs: the two with demonstrations start first, so that the two without meet a milestone
that one of them has reached already, with a success they trail: ASHA stops them there."""
NAMES = ["demos=20,seed=0", "demos=20,seed=1", "demos=0,seed=0", "demos=0,seed=1"]


def tune_file(folder: Path, text: str) -> Path:
    """The tune file ``text`` in ``folder``, beside the scene of short episodes that it may name."""
    (folder / "short.toml").write_text("[task]\nmax_steps = 300\n")
    path = folder / "tune.toml"
    path.write_text(text)
    return path


def tune(*args):
    return runner.invoke(app, ["tune", *map(str, args)])


def rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def acts(policy_path: str) -> bool:
    policy = load_policy(policy_path)
    obs, _ = policy.spec.make().reset(seed=1, options={"target": 20.0})
    return bool(np.isfinite(policy.act(obs)).all())


@pytest.fixture(scope="module")
def demo_grid(ray_cluster, tmp_path_factory):
    """The four trials of :data:`DEMOS`, run to the end of the experiment."""
    folder = tmp_path_factory.mktemp("tune")
    config = tune_file(folder, DEMOS)
    result = tune(config, "--out", folder / "exp", "--json")
    assert result.exit_code == 0, result.output
    return config, folder / "exp", json.loads(result.stdout)


@pytest.mark.slow
def test_each_trial_is_a_training_run_of_its_values_whose_policy_loads(demo_grid):
    _, out, summary = demo_grid
    assert [t["name"] for t in summary["trials"]] == NAMES
    for trial in summary["trials"]:
        run_dir = out / tuning.TRIALS / trial["name"]
        run = runs.read_run_file(run_dir)
        assert run["config"]["demos"] == trial["config"]["demos"] and run["seed"] == trial["seed"]
        assert acts(trial["policy"])
        if trial["status"] == "finished":  # its latest policy, as pivotctl eval takes the folder
            assert run["status"] == "finished" and trial["steps"] == 1024 and trial["policy"] == str(run_dir / runs.POLICY)
            assert acts(run_dir)
    assert "finished" in [t["status"] for t in summary["trials"][:2]]


@pytest.mark.slow
def test_trials_that_trail_at_a_milestone_are_stopped_early_and_keep_their_best_policy(demo_grid):
    _, out, summary = demo_grid
    for trial in summary["trials"][2:]:
        run_dir = out / tuning.TRIALS / trial["name"]
        assert trial["status"] == "stopped" and trial["steps"] == 512 and trial["evaluations"] == 1
        assert runs.read_run_file(run_dir)["status"] == "running"  # cut off at the milestone, as Tune's report left it
        assert trial["policy"] == str(run_dir / runs.BEST)


def test_every_periodic_evaluation_is_reported_to_tune_at_its_env_step(demo_grid):
    _, out, summary = demo_grid
    for trial in summary["trials"]:
        logged = [(int(r["step"]), float(r["success_rate"]))
                  for r in rows(out / tuning.TRIALS / trial["name"] / runs.EVALUATIONS)]
        reported = [(int(r["step"]), float(r["success_rate"]))
                    for r in rows(out / tuning.STATE / trial["name"] / "progress.csv")]
        assert reported == logged and logged[-1][0] == trial["steps"]
        assert trial["best_success"] == max(success for _, success in logged) and trial["last_success"] == logged[-1][1]
    assert [step for step, _ in logged] == [512]  # without demonstrations, none before training
    assert rows(out / tuning.TRIALS / NAMES[0] / runs.EVALUATIONS)[0]["step"] == "0"  # the imitation's, at the start


def test_the_summary_gives_each_configuration_over_its_seeds_and_the_best(demo_grid):
    _, out, summary = demo_grid
    assert summary["complete"] and json.loads((out / tuning.SUMMARY).read_text()) == summary
    imitated, scratch = summary["configs"]
    assert imitated["config"] == {"demos": 20} and scratch["config"] == {"demos": 0}
    for group, trials in ((imitated, summary["trials"][:2]), (scratch, summary["trials"][2:])):
        best = [t["best_success"] for t in trials]
        assert group["seeds"] == [0, 1] and group["trials"] == [t["name"] for t in trials]
        assert group["success_mean"] == pytest.approx(np.mean(best))
        assert group["success_std"] == pytest.approx(np.std(best, ddof=1))
    assert summary["best_config"] == imitated and imitated["success_mean"] > scratch["success_mean"]
    assert summary["best_trial"] == max(summary["trials"], key=lambda t: t["best_success"])["name"]


def test_resuming_an_ended_experiment_trains_nothing_and_gives_the_same_summary(demo_grid):
    config, out, summary = demo_grid
    files = sorted((out / tuning.TRIALS).rglob("*"))
    before = [(f, f.stat().st_mtime_ns) for f in files]
    result = tune(config, "--out", out, "--resume", "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == summary
    assert [(f, f.stat().st_mtime_ns) for f in sorted((out / tuning.TRIALS).rglob("*"))] == before


def test_the_summary_prints_as_tables(demo_grid):
    config, out, _ = demo_grid
    result = tune(config, "--out", out, "--resume")
    assert result.exit_code == 0, result.output
    assert all(name in result.stdout for name in NAMES) and "stopped" in result.stdout
    assert "best configuration: demos=20, success" in result.stdout


def test_a_folder_that_holds_an_experiment_is_not_started_again(demo_grid):
    config, out, _ = demo_grid
    result = tune(config, "--out", out)
    assert result.exit_code == 2 and "already holds an experiment" in result.output and "--resume" in result.output


def test_the_experiment_record_keeps_the_env_it_held_before_the_typed_spec(tmp_path):
    """experiment.json's env holds what a tune file sets, as it always did: a folder written before the env
    spec held the target range and start noise still resumes."""
    experiment = tuning.load_experiment(tune_file(tmp_path, DEMOS))
    assert sorted(experiment.to_dict()["env"]) == ["actuator", "backend", "observation", "part", "scene", "smoothing"]
    assert experiment.env.target_range == runs.EnvSpec.__dataclass_fields__["target_range"].default


def test_resume_refuses_a_tune_file_other_than_the_experiments(demo_grid, tmp_path):
    _, out, _ = demo_grid
    other = tune_file(tmp_path, DEMOS.replace("demos = [20, 0]", "demos = [30, 0]"))
    result = tune(other, "--out", out, "--resume")
    assert result.exit_code == 2 and "differs from the experiment" in result.output


@pytest.mark.slow
def test_an_interrupted_experiment_resumes_and_its_cut_trial_goes_on_from_its_checkpoint(ray_cluster, tmp_path):
    import ray

    config = tune_file(tmp_path, SMOKE.format(steps=1536) + "seed = [3]\n")
    out = tmp_path / "exp"
    driver = subprocess.Popen(  # a second driver on the test's Ray: Ctrl-C reaches it alone
        [sys.executable, "-m", "pivotctl", "tune", str(config), "--out", str(out), "--address",
         ray.get_runtime_context().gcs_address, "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    run_dir = out / tuning.TRIALS / "seed=3"
    while not (run_dir / runs.CHECKPOINTS / "pivot_512_steps.zip").exists() and time.monotonic() < deadline:
        time.sleep(0.2)
    driver.send_signal(signal.SIGINT)
    stdout, stderr = driver.communicate(timeout=120)
    assert driver.returncode == 130, stderr
    assert stderr.strip().splitlines()[-1].endswith(f"pivotctl tune {config} --out {out} --resume continues")
    (cut,) = json.loads(stdout)["trials"]
    assert cut["status"] == "unfinished" and runs.read_run_file(run_dir)["status"] == "running"
    assert runs.latest_checkpoint(run_dir)[0] < 1536

    result = tune(config, "--out", out, "--resume", "--json")
    assert result.exit_code == 0, result.output
    (trial,) = json.loads(result.stdout)["trials"]
    run = runs.read_run_file(run_dir)
    assert trial["status"] == "finished" and run["status"] == "finished" and trial["steps"] == 1536
    assert run["resumes"]  # it went on from its checkpoint rather than start over
    steps = [int(r["step"]) for r in rows(run_dir / runs.EVALUATIONS)]
    assert steps == [512, 1024, 1536]  # each evaluation once, however the trial was cut and continued


def test_configurations_group_trials_by_all_but_the_seed(tmp_path):
    config = tune_file(tmp_path, SMOKE.format(steps=2048) + "learning_rate = [1e-4, 1e-3]\nseed = [0, 1]\n")
    experiment = tuning.load_experiment(config)
    best = {"learning_rate=0.0001,seed=0": 0.5, "learning_rate=0.0001,seed=1": 0.7, "learning_rate=0.001,seed=0": 0.9}
    for name, success in best.items():
        run_dir = tmp_path / tuning.TRIALS / name
        run_dir.mkdir(parents=True)
        (run_dir / runs.EVALUATIONS).write_text(f"step,success_rate\n1024,{success}\n2048,0.25\n")
        status = "finished" if name.endswith("seed=0") else "running"
        (run_dir / runs.RUN_FILE).write_text(json.dumps({"format": runs.FORMAT, "status": status}))
    outcomes = {name: (True, None) for name in best} | {"learning_rate=0.001,seed=1": (False, "RuntimeError: boom")}
    summary = tuning.summarize(experiment, tmp_path, outcomes)
    assert [t["status"] for t in summary["trials"]] == ["finished", "stopped", "finished", "error"]
    assert [t["best_success"] for t in summary["trials"]] == [0.5, 0.7, 0.9, None]
    assert [t["last_success"] for t in summary["trials"]] == [0.25, 0.25, 0.25, None]
    low, high = summary["configs"]
    assert low["config"] == {"learning_rate": 1e-4} and low["seeds"] == [0, 1]
    assert low["success_mean"] == pytest.approx(0.6) and low["success_std"] == pytest.approx(np.std([0.5, 0.7], ddof=1))
    assert high["evaluated"] == 1 and high["success_mean"] == 0.9 and high["success_std"] is None
    assert summary["best_config"] == high and summary["best_trial"] == "learning_rate=0.001,seed=0"
    assert not tuning.summarize(experiment, tmp_path, {})["complete"]  # no trial seen to end: an interrupted run


BAD = [
    ('colour = "red"\n', "unknown key colour in {file} (known: preset, steps, env, train, scheduler, search)"),
    ('[env]\nmaterial = "steel"\n', "unknown key env.material in {file} (known: part, backend,"),
    ('[env]\npart = ""\n[search]\nseed = [0]\n', "env.part in {file} must be 1 or more characters long, got ''"),
    ('preset = 3\n[search]\nseed = [0]\n', "preset in {file} must be a string, got 3"),
    ('preset = "turbo"\n[search]\nseed = [0]\n', "preset in {file} must be one of paper, default,"),
    ('train = 3\n[search]\nseed = [0]\n', "[train] in {file} must be a table"),
    ('[train]\nlearning_rate = 5\n[search]\nseed = [0]\n', "train.learning_rate in {file} must be between 0 and 1, got 5"),
    ('[train]\nwarp = 1\n[search]\nseed = [0]\n', "unknown key train.warp in {file} (known: n_envs,"),
    ('[search]\nlearning_rat = [1e-4]\n', "unknown key search.learning_rat in {file} (known: n_envs,"),
    ('[search]\nlearning_rate = ["fast"]\n', "search.learning_rate[0] in {file} must be a finite number, got 'fast'"),
    ('[search]\nn_epochs = [2.5]\n', "search.n_epochs[0] in {file} must be a whole number, got 2.5"),
    ('[search]\nlog_std_init = [[-1.0]]\n', "search.log_std_init[0] in {file} must be a list of 2 numbers, got [-1.0]"),
    ('[search]\nnet_arch = [[64, 0]]\n', "search.net_arch[0][1] in {file} must be between 1 and 4096, got 0"),
    ('[search]\nlearning_rate = []\n', "search.learning_rate in {file} must list at least 1, got []"),
    ('[search]\n', "[search] in {file} is empty"),
    ('preset = "smoke"\n', "{file} has no [search] table"),
    ('[search]\nlearning_rate = 1e-4\n', "search.learning_rate in {file} must be a list, got 0.0001"),
    ('[search]\nseed = [0, 0]\n', "search.seed in {file} lists a value twice, got [0, 0]"),
    ('[search]\nseed = [-1]\n', "search.seed[0] in {file} must be between 0 and 4,294,967,295, got -1"),
    ('[search]\nseed = [true]\n', "search.seed[0] in {file} must be a whole number, got True"),
    ('[search]\ntotal_steps = [1000]\n', "search.total_steps in {file}: the steps per trial are the file's steps = N"),
    (f'[search]\nseed = {list(range(101))}\n', "search.seed in {file} lists 101 seeds; at most 100"),
    (f'[search]\nn_epochs = {list(range(1, 12))}\nseed = {list(range(100))}\n', "makes 1,100 trials; at most 1,000"),
    ('steps = 1e9\n[search]\nseed = [0]\n', "steps in {file} must be a whole number, got 1000000000.0"),
    ('[train]\neval_every = 1\n[search]\nseed = [0]\n', "eval_every 1 makes more than 1000"),
    ('preset = "default"\n[env]\nactuator = "torque"\n[search]\nseed = [0]\n',
     "demos = 180 need the scripted teacher, which sets positions"),
    ('[env]\npart = "9"\n[search]\nseed = [0]\n', "[env] unknown part '9'; the scene has parts 1, 2, 3"),
    ('[search]\neval_parts = [["1", "9"]]\n', "search.eval_parts[0] in {file} names part '9'"),
    ('[search]\nlr_schedule = ["cosine"]\n',
     "search.lr_schedule[0] in {file} must be one of 'constant' or 'linear', got 'cosine'"),
    ('[scheduler]\ngrace_period = 0\n[search]\nseed = [0]\n', "scheduler.grace_period in {file} must be between 1 and"),
    ('[scheduler]\nreduction_factor = 1\n[search]\nseed = [0]\n',
     "scheduler.reduction_factor in {file} must be between 2 and 16, got 1"),
    ('[scheduler]\nmax_t = 4096\n[search]\nseed = [0]\n',
     "scheduler.max_t in {file} must be at most the steps per trial (2,048), got 4096"),
    ('[scheduler]\nmax_t = 1024\ngrace_period = 2000\n[search]\nseed = [0]\n',
     "scheduler.grace_period in {file} must be at most scheduler.max_t (1,024), got 2000"),
    ('[train]\nn_epochs = 2\n[search]\nn_epochs = [3]\n', "n_epochs in both [train] and [search]"),
    ('[search]\nseed = [0\n', "malformed TOML"),
]
"""Each bad tune file and what its refusal says; ``{file}`` stands for the tune file's path."""


@pytest.mark.parametrize(("text", "message"), BAD)
def test_a_bad_tune_file_is_refused_in_one_line_with_exit_code_2(tmp_path, text, message):
    config = tune_file(tmp_path, 'steps = 2048\n' + text if "steps =" not in text else text)
    result = tune(config, "--out", tmp_path / "exp")
    assert result.exit_code == 2, result.output
    assert result.output.startswith("pivotctl: error: ") and result.output.count("\n") == 1, result.output
    assert message.replace("{file}", str(config)) in result.output and "Traceback" not in result.output
    assert not (tmp_path / "exp").exists()


@pytest.mark.parametrize("address", ["notahost", "127.0.0.1:1", " "])
def test_an_address_where_no_ray_answers_is_refused_in_one_line_before_anything_is_written(tmp_path, address):
    config = tune_file(tmp_path, SMOKE.format(steps=2048) + "seed = [0]\n")
    result = tune(config, "--out", tmp_path / "exp", "--address", address)
    assert result.exit_code == 2 and result.output.startswith("pivotctl: error: "), result.output
    assert result.output.count("\n") == 1 and ("HOST:PORT" in result.output or "cannot reach" in result.output)
    assert not (tmp_path / "exp").exists()


def test_resume_needs_an_experiment_to_resume(tmp_path):
    config = tune_file(tmp_path, SMOKE.format(steps=2048) + "seed = [0]\n")
    result = tune(config, "--out", tmp_path, "--resume")
    assert result.exit_code == 2 and "holds no experiment to resume" in result.output


def test_the_example_tune_file_is_valid():
    experiment = tuning.load_experiment(Path(__file__).resolve().parents[2] / "examples" / "tune.toml")
    assert len(experiment.trials()) == 12 and experiment.grace_period == 25_000
    assert {t.values["seed"] for t in experiment.trials()} == {0, 1}


def test_help_imports_no_ray():
    code = "import sys\nfrom pivotctl.cli import app\ntry:\n    app(['tune', '--help'])\nexcept SystemExit:\n    pass\n" \
           "print('ray' in sys.modules)"
    printed = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60,
                             cwd=os.path.dirname(__file__)).stdout
    assert printed.splitlines()[-1] == "False"


@pytest.mark.slow
def test_an_experiment_shows_its_trials_ending_on_stderr(ray_cluster, tmp_path):
    config = tune_file(tmp_path, SMOKE.format(steps=512) + "seed = [0, 1]\n")
    result = tune(config, "--out", tmp_path / "exp")
    assert result.exit_code == 0, result.output
    assert "trials" in result.stderr and "2/2" in result.stderr and "best " in result.stderr
