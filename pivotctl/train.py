"""``pivotctl train``: PPO (stable-baselines3) on the pivoting task, resumable.

The loop, top to bottom: build the vector env from the env spec, build or load the PPO model, clone
the scripted demonstrations if the preset has them, write the run file, learn with the run's
callbacks (episode log, periodic evaluation, checkpoints, progress, stop on SIGINT/SIGTERM,
imitation steps between updates), then save the policy, a final checkpoint and the reward curve.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from rich.console import Console
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from pivotctl import demos, runs
from pivotctl.callbacks import DemoAnchor, EpisodeLog, PeriodicEval, ProgressBar, StopOnSignal, catch_signals
from pivotctl.evaluation import Summary
from pivotctl.plots import reward_curves
from pivotctl.presets import EVAL_TARGETS, TrainConfig
from pivotctl.runs import EnvSpec, RunError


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


def _vec_env(spec: EnvSpec, config: TrainConfig, seed: int) -> VecEnv:
    """In-process vector env of monitored PivotEnvs (Monitor supplies the episode statistics), each
    drawing its cell per episode if the scene randomizes, on the backends of ``config`` in turn."""
    names = config.train_backends or (spec.backend,)
    specs = iter([dataclasses.replace(spec, backend=names[i % len(names)]) for i in range(config.n_envs)])
    return make_vec_env(lambda: next(specs).make(randomize=True), n_envs=config.n_envs, seed=seed)


def _new_model(venv: VecEnv, config: TrainConfig, seed: int, run_dir: Path) -> PPO:
    arch = list(config.net_arch)
    lr = config.learning_rate
    learning_rate = (lambda progress_remaining: lr * progress_remaining) if config.lr_schedule == "linear" else lr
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
        raise RunError(f"{run_dir} has no checkpoint to resume from")
    try:
        saved = run["config"]
        tuples = {key: tuple(saved[key]) for key in ("net_arch", "log_std_init", "demo_noise", "eval_parts", "train_backends")
                  if saved.get(key) is not None}
        config = TrainConfig(**(saved | tuples))
        return runs.env_spec(run), run["preset"], config, int(run["seed"])
    except (KeyError, TypeError, ValueError) as exc:
        raise RunError(f"{run_dir}/{runs.RUN_FILE} does not describe a training run: {exc}") from None


class TrainingError(RuntimeError):
    """Training stopped on an error; the run was checkpointed first."""


def train(spec: EnvSpec, preset: str, config: TrainConfig, seed: int, run_dir: Path, resume: bool = False,
          console: Console | None = None, command: list[str] | None = None,
          stop_at_success: float | None = None) -> TrainResult:
    """Train (or, with ``resume``, continue) the run in ``run_dir`` until ``config.total_steps``.

    ``command`` is recorded in the run file as the command line that made the run (or, with
    ``resume``, appended to its resumes). With ``stop_at_success``, training ends early once a
    periodic evaluation reaches that success rate.
    """
    command = command or ["pivotctl", "train"]
    console = console or Console(stderr=True)
    start = time.perf_counter()
    torch.set_num_threads(1)  # small MLPs: one thread beats contention on two cores
    run_dir.mkdir(parents=True, exist_ok=True)

    if resume:
        model, provenance = _resume(spec, config, seed, run_dir, command)
        console.print(f"resuming {run_dir} at step {model.num_timesteps:,}")
    else:
        venv = _vec_env(spec, config, seed)
        if config.normalize_reward:
            venv = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=config.gamma)
        model, provenance = _new_model(venv, config, seed, run_dir), {"command": command, "resumes": []}
    imitation = None
    if config.demos and (not resume or config.demo_anchor):  # a resumed anchor collects the same episodes again
        observations, actions = demos.collect(spec, config.demos, seed=50_000 + seed, noise=config.demo_noise)
        imitation = demos.Imitation(model, observations, actions, seed=seed)
        if not resume:
            loss = imitation.fit()
            console.print(f"imitated {config.demos} scripted episodes ({len(actions):,} steps, loss {loss:.4f})")

    def record(status: str) -> None:
        runs.write_run_file(run_dir, spec, preset, config, seed, model.num_timesteps, status, **provenance)

    record("running")
    evaluation = PeriodicEval(spec, run_dir, EVAL_TARGETS, config.eval_runs, config.eval_every, seed=10_000 + seed,
                              stop_at=stop_at_success, at_start=config.demos > 0, parts=config.eval_parts)
    stop = StopOnSignal()
    callbacks = CallbackList([
        EpisodeLog(run_dir),
        evaluation,
        CheckpointCallback(save_freq=max(config.checkpoint_every // config.n_envs, 1),
                           save_path=str(run_dir / runs.CHECKPOINTS), name_prefix=runs.CHECKPOINT_PREFIX,
                           save_vecnormalize=True),
        ProgressBar(config.total_steps, console, evaluation),
        stop,
        *([DemoAnchor(imitation, config.demo_anchor)] if imitation is not None and config.demo_anchor else []),
    ])
    remaining = max(config.total_steps - model.num_timesteps, 0)
    with catch_signals(stop):  # also over the saving below, so a second Ctrl-C cannot cut a file in half
        try:
            if remaining:
                model.learn(total_timesteps=remaining, callback=callbacks, reset_num_timesteps=False, tb_log_name="ppo")
        except Exception as exc:
            _save(model, run_dir)
            record("failed")
            raise TrainingError(f"training failed at step {model.num_timesteps:,} ({type(exc).__name__}: {exc}); "
                                f"checkpoint saved, --resume {run_dir} continues") from exc
        status = "interrupted" if stop.signal is not None else "finished"
        _save(model, run_dir)
        final_eval_due = not evaluation.reached_goal and evaluation.last_step != model.num_timesteps
        if status == "finished" and remaining and final_eval_due:
            evaluation.run()  # the final policy's evaluation
            model.logger.dump(model.num_timesteps)
        if (run_dir / runs.EPISODES).is_file():
            reward_curves([run_dir], run_dir / runs.REWARD_CURVE)
        record(status)
    console.print(f"{status} at step {model.num_timesteps:,}: {run_dir}")
    latest: Summary | None = evaluation.latest
    return TrainResult(
        run_dir=str(run_dir), status=status, steps_done=model.num_timesteps,
        wall_time=time.perf_counter() - start, latest_eval=dataclasses.asdict(latest) if latest else None,
        best_success_rate=evaluation.best[0] if evaluation.best else None,
    )


def _resume(spec: EnvSpec, config: TrainConfig, seed: int, run_dir: Path, command: list[str]) -> tuple[PPO, dict]:
    """The model of the newest checkpoint, its env, and the run's provenance with this resume added.

    The logs are cut back to the checkpoint's step (a run killed after it logged more than it saved
    would otherwise log those episodes twice), and the envs are seeded anew from the step count so
    that the resumed run does not replay the targets and noise of its start.
    """
    run = runs.read_run_file(run_dir)
    steps, checkpoint = runs.latest_checkpoint(run_dir)  # type: ignore[misc]
    venv = _vec_env(spec, config, seed + steps)
    try:
        if config.normalize_reward:
            venv = VecNormalize.load(str(runs.checkpoint_vecnormalize(run_dir, steps)), venv)
        model = PPO.load(checkpoint, env=venv, device="cpu", tensorboard_log=str(run_dir / runs.TENSORBOARD))
    except Exception as exc:  # noqa: BLE001 - a truncated or foreign checkpoint, in whatever way it fails
        raise RunError(f"cannot resume from {checkpoint}: {type(exc).__name__}: {exc}") from None
    for log in (runs.EPISODES, runs.EVALUATIONS):
        runs.truncate_log(run_dir / log, steps)
    return model, {"command": run.get("command", []), "resumes": run.get("resumes", []) + [command]}


def _save(model: PPO, run_dir: Path) -> None:
    """The latest policy, and a checkpoint at the current step so that ``--resume`` continues here.

    Each file is written beside its place and then moved there, so none is ever left half written.
    """
    checkpoint = run_dir / runs.CHECKPOINTS / f"{runs.CHECKPOINT_PREFIX}_{model.num_timesteps}_steps.zip"
    checkpoint.parent.mkdir(exist_ok=True)
    venv = model.get_vec_normalize_env()
    for path in (run_dir / runs.POLICY, checkpoint):
        runs.atomic_write(path, model.save)
    if venv is not None:
        for path in (run_dir / runs.VECNORMALIZE, runs.checkpoint_vecnormalize(run_dir, model.num_timesteps)):
            runs.atomic_write(path, lambda tmp: venv.save(str(tmp)))
