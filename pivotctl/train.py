"""``pivotctl train``: PPO (stable-baselines3) on the pivoting task, resumable.

The loop, top to bottom: lock the run folder (one writer), build the vector env from the env spec,
build the PPO model (on resume: fresh from the run's config, then given a checkpoint's weights,
optimizer state and step count, read as data: nothing in a checkpoint is unpickled), clone the
scripted demonstrations if the preset has them, write the run file, learn with the run's callbacks
(episode log, periodic evaluation, checkpoints, progress, stop on SIGINT/SIGTERM, imitation steps
between updates), then save the policy, a final checkpoint and the reward curve.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import reprlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from pivotctl import backends, demos, runs, sb3zip, settings, specs
from pivotctl.callbacks import (
    Checkpoint,
    DemoAnchor,
    EpisodeLog,
    PeriodicEval,
    ProgressBar,
    ProgressLines,
    StopOnSignal,
    catch_signals,
    normalization_stats,
    save_checkpoint,
)
from pivotctl.evaluation import Summary
from pivotctl.folders import missing_folders, remove_made
from pivotctl.plots import reward_curves
from pivotctl.presets import EVAL_TARGETS, TrainConfig
from pivotctl.recording import RecordingError
from pivotctl.runs import EnvSpec, RunError
from pivotctl.scene import Scene, SceneError
from pivotctl.tunings import TUNINGS


@dataclass(frozen=True)
class TrainResult:
    """What a finished or interrupted run reports."""

    run_dir: str
    status: str
    """``finished`` or ``interrupted``."""
    steps_done: int
    wall_time: float
    """Seconds spent in this invocation."""
    latest_eval: dict | None
    best_success_rate: float | None
    stopped_early: bool = False
    """Whether the run ended before its steps because an evaluation reached ``stop_at_success``."""


def _vec_env(spec: EnvSpec, config: TrainConfig, seed: int) -> VecEnv:
    """In-process vector env of monitored PivotEnvs (Monitor supplies the episode statistics), each
    drawing its cell per episode if the scene randomizes, on the backends of ``config`` in turn."""
    names = config.train_backends or (spec.backend,)
    specs = iter([dataclasses.replace(spec, backend=names[i % len(names)]) for i in range(config.n_envs)])
    return make_vec_env(lambda: next(specs).make(randomize=True), n_envs=config.n_envs, seed=seed)


def _normalized(venv: VecEnv, config: TrainConfig, stats: dict[str, float] | None = None) -> VecNormalize:
    """``venv`` with its rewards normalized (never its observations: their scales are fixed in
    :mod:`pivotctl.rules`), from fresh statistics or, on resume, from a checkpoint's ``stats``."""
    if stats is None:
        return VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=config.gamma)
    normalized = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=stats["gamma"], epsilon=stats["epsilon"],
                              clip_reward=stats["clip_reward"])
    normalized.ret_rms.mean = np.float64(stats["ret_mean"])
    normalized.ret_rms.var = np.float64(stats["ret_var"])
    normalized.ret_rms.count = stats["ret_count"]
    return normalized


def _new_model(venv: VecEnv, config: TrainConfig, seed: int, run_dir: Path) -> PPO:
    """A PPO model for ``config``, freshly initialized from ``seed`` (which also seeds ``venv``).

    SB3 gives the learning-rate schedule the remaining fraction of the run's total steps, recomputed
    from the step count, so a resumed model follows the same decay; the last rollout may overshoot
    the total, where the rate stays at zero rather than turning negative.
    """
    arch = list(config.net_arch)
    lr = config.learning_rate
    learning_rate = ((lambda progress_remaining: lr * max(progress_remaining, 0.0)) if config.lr_schedule == "linear"
                     else lr)
    model = PPO(
        "MlpPolicy", venv, n_steps=config.n_steps, batch_size=config.batch_size, n_epochs=config.n_epochs,
        learning_rate=learning_rate, gamma=config.gamma, gae_lambda=config.gae_lambda,
        clip_range=config.clip_range, ent_coef=config.ent_coef, vf_coef=config.vf_coef,
        max_grad_norm=config.max_grad_norm, target_kl=config.target_kl,
        policy_kwargs={"net_arch": {"pi": arch, "vf": arch}},
        tensorboard_log=str(run_dir / runs.TENSORBOARD), seed=seed, device="cpu", verbose=0,
    )
    with torch.no_grad():  # SB3 takes one initial log std for all actions; this run wants one per action
        model.policy.log_std.copy_(torch.tensor(config.log_std_init, dtype=torch.float32))
    return model


def resume_settings(run_dir: Path) -> tuple[EnvSpec, str, TrainConfig, int]:
    """Env spec, preset name, config and seed of the run in ``run_dir``, to continue it."""
    run = runs.read_run_file(run_dir)
    if runs.latest_checkpoint(run_dir) is None:
        stopped = run.get("status") == "running"
        hint = f"; it stopped before its first one: start it over with --out {run_dir}" if stopped else ""
        raise RunError(f"{run_dir} has no checkpoint to resume from{hint}")
    runs.check_logs(run_dir)  # the logs are cut back to the checkpoint once the run is locked: refused before that
    try:
        saved = run["config"]
        if not isinstance(saved, dict):
            raise TypeError(f"its config is not a table of settings, got {reprlib.repr(saved)}")
        config = settings.train_config(saved, "config")
        spec = runs.env_spec(run)
        _check_names(config, spec.scene)
    except (KeyError, TypeError, ValueError, SceneError) as exc:
        raise RunError(f"{run_dir}/{runs.RUN_FILE} does not describe a training run: {exc}") from None
    _check_a_checkpoint_reads(run_dir, config)
    return spec, run["preset"], config, int(run["seed"])


def _check_a_checkpoint_reads(run_dir: Path, config: TrainConfig) -> None:
    """Refuse a run none of whose checkpoints reads as data (its counters and statistics), before the run is
    locked, so that a resume that cannot start leaves the folder as it found it. The weights are read once
    the run is locked (:func:`_resume`), which skips a checkpoint that fails there too."""
    skipped = []
    for steps, checkpoint in runs.checkpoints(run_dir):
        try:
            _counters(sb3zip.read_data(checkpoint), steps)
            if config.normalize_reward:
                _checkpoint_stats(run_dir, steps)
            return
        except Exception as exc:  # noqa: BLE001 - a truncated, corrupt or foreign checkpoint, in whatever way it fails
            skipped.append(_skip_reason(checkpoint, exc))
    raise RunError(f"cannot resume {run_dir}: no checkpoint of it loads (the newest, {skipped[0]})")


def _skip_reason(checkpoint: Path, exc: Exception) -> str:
    """Why ``checkpoint`` does not load, in one line."""
    reason = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"
    return f"{checkpoint.name}: {' '.join(reason.split())[:300]}"


def _check_names(config: TrainConfig, scene: Scene) -> None:
    """The parts ``config`` evaluates on are the scene's, and the backends it trains on are installed."""
    for name in config.eval_parts or ():
        scene.part(name)
    known = backends.names()
    for name in config.train_backends or ():
        if name not in known:
            raise ValueError(f"config.train_backends names backend {name!r}; choose from {', '.join(known)}")


class TrainingError(RuntimeError):
    """Training stopped on an error; the run was checkpointed first."""


def train(spec: EnvSpec, preset: str, config: TrainConfig, seed: int, run_dir: Path, resume: bool = False,
          console: Console | None = None, command: list[str] | None = None,
          stop_at_success: float | None = None,
          on_evaluation: Callable[[int, Summary], None] | None = None) -> TrainResult:
    """Train (or, with ``resume``, continue) the run in ``run_dir`` until ``config.total_steps``.

    ``command`` is recorded in the run file as the command line that made the run (or, with
    ``resume``, appended to its resumes). With ``stop_at_success``, training ends early once a
    periodic evaluation reaches that success rate. ``on_evaluation(step, summary)`` is called after each
    periodic evaluation (a tuner's report).

    The run folder is locked for the duration (:class:`runs.RunLock`): a second writer gets a
    :class:`RunError` naming the first. A new run refuses a folder that holds a run, except one killed
    before its first checkpoint, which starts over, and a folder that holds a file of a name training
    writes (:func:`runs.written_names`): it would be written over, so it is refused rather than lost;
    anything else in the folder is left alone. A new run that fails or is interrupted before its first
    checkpoint removes what it wrote, the lock file if it made it, and the folders it made if they are
    empty by then; nothing else. A file that cannot be written (a full disk) is a :class:`RunError`
    naming the folder, after which a run with a checkpoint can be resumed.
    A config with demonstrations needs the position actuator, the scripted teacher's
    (:func:`pivotctl.specs.check_demonstrations`).
    """
    specs.check_demonstrations(config.demos, spec)
    command = command or ["pivotctl", "train"]
    console = console or Console(stderr=True)
    torch.set_num_threads(1)  # small MLPs: one thread beats contention on two cores
    made = missing_folders(run_dir)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        remove_made(made)
        raise RunError(f"cannot write to {run_dir}: {exc.strerror or exc}") from None
    lock_file = run_dir / runs.LOCK
    lock_made, locked, kept, done = not lock_file.exists(), False, resume, False
    try:
        with runs.RunLock(run_dir) as lock:
            locked = True  # the lock file is this call's to remove (if it made it): refused, it is another's
            if lock.took_over is not None:
                _note(console, f"took over the lock of process {lock.took_over}, which is no longer running")
            if not resume:
                _claim(run_dir, console)
            try:
                result = _train(spec, preset, config, seed, run_dir, resume, console, command, stop_at_success,
                                on_evaluation)
                kept = done = True
                return result
            except BaseException:
                kept = resume or runs.latest_checkpoint(run_dir) is not None
                if not kept:
                    runs.clear(run_dir)  # all of it this run's: a folder with these names was refused
                raise
    except (OSError, RecordingError) as exc:  # a full disk, among others: the file that failed is not left in part
        failed = str(exc) if isinstance(exc, RecordingError) else f"cannot write to {run_dir}: {exc.strerror or exc}"
        then = f"--resume {run_dir} continues from its last checkpoint" if kept else "nothing was kept"
        raise RunError(f"{failed}; {then}") from None
    finally:
        if not kept:  # once released: the lock file if this call made it, then the folders it made if empty
            remove_made(made, files=[lock_file] if lock_made and locked else [])
        elif resume and lock_made and locked and not done:  # a resume refused or failed: the lock file it made, no more
            lock_file.unlink(missing_ok=True)


@contextlib.contextmanager
def phase(console: Console, what: str, total: int) -> Iterator[Callable[[], None]]:
    """The progress of one of the phases before PPO's own (``what`` done of ``total``), as PPO's is shown: a bar
    on a terminal, else plain lines (:class:`~pivotctl.callbacks.ProgressLines`); yields its advance."""
    if not console.is_terminal:
        yield ProgressLines(console, what, total).advance
        return
    columns = (TextColumn(f"[bold]{what}"), BarColumn(bar_width=24), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("ETA"), TimeRemainingColumn(compact=True))
    with Progress(*columns, console=console) as progress:
        task = progress.add_task(what, total=total)
        yield lambda: progress.advance(task)


def _note(console: Console, text: str) -> None:
    """One line on the console (stderr), as written: no wrapping, no markup."""
    console.print(text, soft_wrap=True, markup=False, highlight=False)


def _claim(run_dir: Path, console: Console) -> None:
    """Make the locked ``run_dir`` ready for a new run (:func:`pivotctl.runs.check_claimable`): a run killed
    before its first checkpoint starts over."""
    if runs.check_claimable(run_dir):
        _note(console, f"{run_dir} holds a run that was stopped before its first checkpoint; starting it over")
        runs.clear(run_dir)


def _train(spec: EnvSpec, preset: str, config: TrainConfig, seed: int, run_dir: Path, resume: bool,
           console: Console, command: list[str], stop_at_success: float | None,
           on_evaluation: Callable[[int, Summary], None] | None) -> TrainResult:
    """The body of :func:`train`, in the locked and claimed ``run_dir``."""
    start = time.perf_counter()
    if resume:
        model, provenance = _resume(spec, config, seed, run_dir, command, console)
        _note(console, f"resuming {run_dir} at step {model.num_timesteps:,}")
    else:
        venv = _vec_env(spec, config, seed)
        if config.normalize_reward:
            venv = _normalized(venv, config)
        model, provenance = _new_model(venv, config, seed, run_dir), {"command": command, "resumes": []}
    imitation = None
    if config.demos and (not resume or config.demo_anchor):  # a resumed anchor collects the same episodes again
        with phase(console, "demonstrations", config.demos) as advance:
            observations, actions = demos.collect(spec, config.demos, seed=50_000 + seed, noise=config.demo_noise,
                                                  backends=config.train_backends, on_episode=advance,
                                                  tuning=None if config.demo_tuning is None else TUNINGS[config.demo_tuning],
                                                  successes_only=config.demo_successes_only)
        imitation = demos.Imitation(model, observations, actions, seed=seed, grip_expectile=config.demo_grip_expectile,
                                    observation_noise=demos.command_noise(spec.observation, config.demo_command_noise))
        if not resume:
            with phase(console, "imitation epochs", config.demo_epochs) as advance:
                loss = imitation.fit(epochs=config.demo_epochs, on_epoch=advance)
            kept = " (those the teacher succeeds in)" if config.demo_successes_only else ""
            console.print(f"imitated {config.demos} scripted episodes{kept} ({len(actions):,} steps, loss {loss:.4f})")
    rollout = config.n_steps * config.n_envs
    remaining = max(config.total_steps - model.num_timesteps, 0)
    planned = model.num_timesteps + math.ceil(remaining / rollout) * rollout
    if planned != max(config.total_steps, model.num_timesteps):
        _note(console, f"training runs to {planned:,} steps rather than {config.total_steps:,}: PPO collects whole "
                       f"rollouts of {rollout:,} env steps")

    def record(status: str) -> None:
        runs.write_run_file(run_dir, spec, preset, config, seed, model.num_timesteps, status, **provenance)

    record("running")
    evaluation = PeriodicEval(spec, run_dir, EVAL_TARGETS, config.eval_runs, config.eval_every, seed=10_000 + seed,
                              stop_at=stop_at_success, at_start=config.demos > 0, parts=config.eval_parts,
                              backends=config.train_backends, on_evaluation=on_evaluation)
    stop = StopOnSignal()
    callbacks = CallbackList([
        EpisodeLog(run_dir),
        ProgressBar(planned, console, evaluation),  # before the evaluation, so that it shows the one at step 0
        evaluation,
        Checkpoint(run_dir, config.checkpoint_every),
        stop,
        *([DemoAnchor(imitation, config.demo_anchor)] if imitation is not None and config.demo_anchor else []),
    ])
    with catch_signals(stop):  # also over the saving below, so a second Ctrl-C cannot cut a file in half
        _learn(model, remaining, callbacks, run_dir, record)
        status = "interrupted" if stop.signal is not None else "finished"
        _save(model, run_dir)
        final_eval_due = not evaluation.reached_goal and evaluation.last_step != model.num_timesteps
        if status == "finished" and remaining and final_eval_due:
            evaluation.run()  # the final policy's evaluation
            model.logger.dump(model.num_timesteps)
        if (run_dir / runs.EPISODES).is_file():
            runs.atomic_write(run_dir / runs.REWARD_CURVE, lambda tmp: reward_curves([run_dir], tmp))
        record(status)
    if evaluation.reached_goal:
        _note(console, f"stopped early at step {model.num_timesteps:,}: the evaluation's success "
                       f"{evaluation.latest.success_rate:.0%} reached --stop-at-success {stop_at_success:g}")
    latest: Summary | None = evaluation.latest
    return TrainResult(
        run_dir=str(run_dir), status=status, steps_done=model.num_timesteps,
        wall_time=time.perf_counter() - start, latest_eval=dataclasses.asdict(latest) if latest else None,
        best_success_rate=evaluation.best[0] if evaluation.best else None, stopped_early=evaluation.reached_goal,
    )


def _learn(model: PPO, remaining: int, callbacks: CallbackList, run_dir: Path,
           record: Callable[[str], None]) -> None:
    """PPO's ``remaining`` steps. An error is answered with a checkpoint and :class:`TrainingError`, except
    a file that cannot be written (a full disk): more writes would fail as well, so it is raised as it is."""
    try:
        if remaining:
            model.learn(total_timesteps=remaining, callback=callbacks, reset_num_timesteps=False, tb_log_name="ppo")
    except (OSError, RecordingError):
        raise
    except Exception as exc:
        _save(model, run_dir)
        record("failed")
        raise TrainingError(f"training failed at step {model.num_timesteps:,} ({type(exc).__name__}: {exc}); "
                            f"checkpoint saved, --resume {run_dir} continues") from exc


def _resume(spec: EnvSpec, config: TrainConfig, seed: int, run_dir: Path, command: list[str],
            console: Console) -> tuple[PPO, dict]:
    """The model of the newest checkpoint that loads, its env, and the run's provenance with this resume added.

    A checkpoint that does not load (truncated, its statistics missing or corrupt, or not this run's)
    is skipped for the one before it, and named on stderr with the reason. The logs are cut back to
    the checkpoint's step (a run killed after it logged more than it saved would otherwise log those
    episodes twice), and the model and envs are seeded anew from the step count so that the resumed
    run does not replay the targets and noise of its start.
    """
    run = runs.read_run_file(run_dir)
    skipped = []
    for steps, checkpoint in runs.checkpoints(run_dir):
        try:
            model = _load_checkpoint(spec, config, seed + steps, run_dir, steps, checkpoint)
            break
        except Exception as exc:  # noqa: BLE001 - a truncated, corrupt or foreign checkpoint, in whatever way it fails
            skipped.append(_skip_reason(checkpoint, exc))
    else:
        newest = f" (the newest, {skipped[0]})" if skipped else ""
        raise RunError(f"cannot resume {run_dir}: no checkpoint of it loads{newest}")
    for line in skipped:
        _note(console, f"skipped checkpoint {line}")
    for log in (runs.EPISODES, runs.EVALUATIONS):
        runs.truncate_log(run_dir / log, steps)
    return model, {"command": run.get("command", []), "resumes": run.get("resumes", []) + [command]}


def _load_checkpoint(spec: EnvSpec, config: TrainConfig, seed: int, run_dir: Path, steps: int, checkpoint: Path) -> PPO:
    """A model built fresh for ``config`` and given the checkpoint's weights, optimizer state, counters
    and normalization statistics, all read as data (JSON, and tensors with ``weights_only``)."""
    counters = _counters(sb3zip.read_data(checkpoint), steps)
    stats = _checkpoint_stats(run_dir, steps) if config.normalize_reward else None
    state = {"policy": sb3zip.read_weights(checkpoint, sb3zip.POLICY_WEIGHTS),
             "policy.optimizer": sb3zip.read_weights(checkpoint, sb3zip.OPTIMIZER_STATE)}
    venv = _vec_env(spec, config, seed)
    try:
        model = _new_model(venv if stats is None else _normalized(venv, config, stats), config, seed, run_dir)
        model.set_parameters(state, exact_match=True, device="cpu")
    except BaseException:
        venv.close()
        raise
    model.num_timesteps, model._n_updates, model._episode_num = counters
    return model


def _counters(data: dict, steps: int) -> tuple[int, int, int]:
    """The step, update and episode counts of a checkpoint's data, checked, the step against its name."""
    counts = []
    for key in ("num_timesteps", "_n_updates", "_episode_num"):
        value = data.get(key)
        if type(value) is not int or value < 0:
            raise RunError(f"its {key} is {value!r}, not a whole number of at least 0")
        counts.append(value)
    if counts[0] != steps:
        raise RunError(f"it holds step {counts[0]}, not the {steps} of its name")
    return counts[0], counts[1], counts[2]


def _checkpoint_stats(run_dir: Path, steps: int) -> dict[str, float]:
    """The normalization statistics of the checkpoint at ``steps``, from JSON; never from a pickle."""
    path = runs.checkpoint_vecnormalize(run_dir, steps)
    pickled = path.with_suffix(".pkl")
    if not path.exists() and pickled.exists():
        raise RunError(f"its normalization statistics are only a pickle ({pickled.name}), and pickles are not loaded")
    return runs.read_normalization(path)


def _save(model: PPO, run_dir: Path) -> None:
    """The latest policy, and a checkpoint at the current step so that ``--resume`` continues here.

    Each file is written beside its place and then moved there, so none is ever left half written.
    """
    runs.atomic_write(run_dir / runs.POLICY, model.save)
    venv = model.get_vec_normalize_env()
    if venv is not None:
        runs.write_normalization(run_dir / runs.VECNORMALIZE, normalization_stats(venv))
    save_checkpoint(model, run_dir)
