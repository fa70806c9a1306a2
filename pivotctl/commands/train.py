"""``pivotctl train``: a new PPO run, or the continuation of one, from the command line."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from pivotctl import caps, jsonout
from pivotctl.commands.common import (
    JsonOption,
    RobotOption,
    SceneOption,
    SmoothingOption,
    bad_input,
    check_backend,
    check_choice,
    check_range,
    check_seed,
    console,
    fail,
    smoothing_limits,
    split,
)
from pivotctl.presets import PRESETS, TrainConfig
from pivotctl.presets import preset as make_preset

if TYPE_CHECKING:
    from pivotctl.runs import EnvSpec

FIXED_BY_RUN = ("preset", "actuator", "part", "scene", "backend", "observation", "smoothing", "robot", "envs", "seed",
                "out")
"""``train`` options that a resumed run takes from its run file."""


def train(
    ctx: typer.Context,
    preset: Annotated[str, typer.Option(help=f"Hyperparameters: {', '.join(PRESETS)}.")] = "default",
    actuator: Annotated[str, typer.Option(help="Joint R actuation: position (industrial) or torque.")] = "position",
    part: Annotated[str, typer.Option(help="Catalog part to train on.")] = "1",
    scene: SceneOption = None,
    backend: Annotated[str, typer.Option(help="Simulator backend, or several comma-separated: the training envs "
                                               "take them in turn, the periodic evaluation takes each.")] = "mujoco",
    observation: Annotated[str, typer.Option(help="Observation: full, paper (eq. 2 exactly), part (full with the "
                                                   "part's mass and size, and the error per zone half-width), "
                                                   "command (part with the action last sent) or integral "
                                                   "(command with the error's integral).")] = "full",
    smoothing: SmoothingOption = "none",
    robot: RobotOption = None,
    envs: Annotated[int | None, typer.Option(help="Parallel in-process envs (the preset's by default).")] = None,
    steps: Annotated[int | None, typer.Option(help="Total env steps (the preset's by default), rounded up to whole "
                                                   "PPO rollouts.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the policy initialization and the envs.")] = 0,
    out: Annotated[Path | None, typer.Option(help="New run folder (default: runs/ACTUATOR-partPART-seedSEED).")] = None,
    resume: Annotated[Path | None, typer.Option(help="Continue the run in this folder from its last checkpoint.")] = None,
    eval_every: Annotated[int | None, typer.Option(help="Env steps between periodic evaluations.")] = None,
    checkpoint_every: Annotated[int | None, typer.Option(help="Env steps between checkpoints.")] = None,
    eval_runs: Annotated[int | None, typer.Option(help="Episodes per target in each periodic evaluation.")] = None,
    eval_parts: Annotated[str | None, typer.Option(help="Comma-separated parts of the periodic evaluation "
                                                        "(default: the training part).")] = None,
    stop_at_success: Annotated[float | None, typer.Option(help="End early once an evaluation reaches this "
                                                                "success rate (0-1).")] = None,
    as_json: JsonOption = False,
) -> None:
    """Learn pivoting with PPO; Ctrl-C saves a checkpoint that --resume continues from (exit code 130).

    Examples:

    \b
        pivotctl train
        pivotctl train --actuator torque --preset scratch --steps 2000000 --out runs/torque
        pivotctl train --smoothing ruckig --preset smoothed --stop-at-success 0.8
        pivotctl train --preset randomized --scene examples/randomized.toml --observation part
        pivotctl train --backend mujoco,pybullet --scene examples/randomized.toml --observation part
        pivotctl train --preset deploy --scene examples/randomized.toml --observation integral --smoothing ruckig \\
            --backend mujoco,pybullet --out runs/deploy
        pivotctl train --resume runs/position-part1-seed0 --steps 3000000
    """
    from pivotctl import runs
    from pivotctl.train import TrainingError, resume_settings  # torch and stable-baselines3: only for training
    from pivotctl.train import train as run_training

    _check_numbers(steps, envs, eval_every, checkpoint_every, eval_runs, seed, stop_at_success, eval_parts)
    backends_ = split(backend) or ()
    overrides = {"total_steps": steps, "n_envs": envs, "eval_every": eval_every, "checkpoint_every": checkpoint_every,
                 "eval_runs": eval_runs, "eval_parts": split(eval_parts),
                 "train_backends": backends_ if len(backends_) > 1 else None}
    with bad_input():
        if resume is not None:
            fixed = [name for name in FIXED_BY_RUN if _given(ctx, name)]
            if fixed:
                fail(f"--resume continues the run as it was made; drop {', '.join('--' + n.replace('_', '-') for n in fixed)}")
            spec, preset, config, seed = resume_settings(resume)
            config = dataclasses.replace(config, **{k: v for k, v in overrides.items() if v is not None})
            run_dir = resume
        else:
            check_choice("preset", preset, tuple(PRESETS))
            for name in backends_[1:]:
                check_backend(name)
            spec = _new_spec(scene, part, backends_[0] if backends_ else backend, actuator, observation, smoothing, robot,
                             overrides["eval_parts"] or ())
            config = make_preset(preset, **overrides)
            shaping = "-ruckig" if spec.smoothing is not None else ""
            run_dir = out or Path("runs") / f"{actuator}{shaping}-part{part}-seed{seed}"
        runs.check_writable(run_dir)  # a folder that holds a run is refused under its lock, by training
        _check_intervals(config)
        try:
            result = run_training(spec, preset, config, seed, run_dir, resume=resume is not None,
                                  command=_command_line(ctx, explicit_only=resume is not None),
                                  stop_at_success=stop_at_success)
        except TrainingError as exc:
            typer.echo(f"pivotctl: {exc}", err=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:  # before learning began (demonstrations, cloning): nothing to checkpoint yet
            kept = (f"{run_dir} is as it was; --resume {run_dir} continues from its last checkpoint" if resume
                    else f"nothing was kept ({run_dir} holds no run)")
            typer.echo(f"pivotctl: interrupted before training began; {kept}", err=True)
            raise typer.Exit(130) from None
    if as_json:
        typer.echo(jsonout.dumps(dataclasses.asdict(result)))
    else:
        latest = result.latest_eval
        console.print(f"{result.status}: {result.steps_done:,} steps in {result.wall_time:.0f} s -> {result.run_dir}")
        if latest:
            console.print(f"latest evaluation: success {latest['success_rate']:.0%}, mean |error| "
                          f"{latest['mean_abs_error']:.2f} deg, drops {latest['drop_rate']:.0%}")
    if result.status == "interrupted":
        typer.echo(f"pivotctl: interrupted at step {result.steps_done:,}; checkpoint saved, --resume {result.run_dir} "
                   "continues", err=True)
        raise typer.Exit(130)  # like a shell's Ctrl-C


def _check_numbers(steps: int | None, envs: int | None, eval_every: int | None, checkpoint_every: int | None,
                   eval_runs: int | None, seed: int, stop_at_success: float | None, eval_parts: str | None) -> None:
    """``train``'s counts, seed, goal and part list, before anything is loaded."""
    for name, value, most in (("--steps", steps, caps.TRAIN_STEPS_MAX), ("--envs", envs, caps.ENVS_MAX),
                              ("--eval-every", eval_every, caps.TRAIN_STEPS_MAX),
                              ("--checkpoint-every", checkpoint_every, caps.TRAIN_STEPS_MAX),
                              ("--eval-runs", eval_runs, caps.RUNS_PER_CELL_MAX)):
        if value is not None and value < 1:
            fail(f"{name} must be a positive whole number, got {value}")
        check_range(name, value, 1, most)
    check_seed(seed)
    if stop_at_success is not None and not 0 < stop_at_success <= 1:
        fail(f"--stop-at-success must be in (0, 1], got {stop_at_success}")
    if eval_parts is not None and not split(eval_parts):
        fail(f"--eval-parts {eval_parts!r} names no part")


def _check_intervals(config: TrainConfig) -> None:
    """At most :data:`caps.INTERVALS_MAX` periodic evaluations and checkpoints in a run."""
    for name, every in (("--eval-every", config.eval_every), ("--checkpoint-every", config.checkpoint_every)):
        if config.total_steps / every > caps.INTERVALS_MAX:
            fail(f"{name} {every} makes more than {caps.INTERVALS_MAX} of them in {config.total_steps} steps")


def _new_spec(scene: Path | None, part: str, backend: str, actuator: str, observation: str, smoothing: str,
              robot: Path | None, eval_parts: tuple[str, ...]) -> EnvSpec:
    """The env of a new training run, every choice checked."""
    from pivotctl.backends import ACTUATORS
    from pivotctl.rules import OBSERVATION_MODES
    from pivotctl.runs import EnvSpec
    from pivotctl.scene import load_scene, scene_to_dict

    check_choice("actuator", actuator, ACTUATORS)
    check_backend(backend)
    check_choice("observation", observation, OBSERVATION_MODES)
    cell = load_scene(scene)
    for name in (part, *eval_parts):
        cell.part(name)
    if smoothing == "ruckig" and actuator != "position":
        fail("--smoothing ruckig shapes position setpoints; it needs --actuator position")
    return EnvSpec(scene=scene_to_dict(cell), part=part, backend=backend, actuator=actuator,
                   observation=observation, smoothing=smoothing_limits(smoothing, robot, cell))


def _given(ctx: typer.Context, name: str) -> bool:
    """Whether option ``name`` was given on the command line (typer vendors click, so by the source's name)."""
    source = ctx.get_parameter_source(name)
    return source is not None and source.name == "COMMANDLINE"


def _command_line(ctx: typer.Context, explicit_only: bool = False) -> list[str]:
    """The invocation as an equivalent command line for run files: every option spelt out, or with
    ``explicit_only`` just those given (a resume, whose other options come from the run)."""
    words = ["pivotctl", ctx.info_name or ""]
    flags = {param.name: param.opts[0] for param in ctx.command.params}
    for name, value in ctx.params.items():
        if explicit_only and not _given(ctx, name):
            continue
        if isinstance(value, bool):
            words += [flags[name]] if value else []
        elif value is not None:
            words += [flags[name], str(value)]
    return words
