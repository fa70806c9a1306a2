"""``pivotctl train``: a new PPO run, or the continuation of one, from the command line."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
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
    check_backends,
    check_choice,
    check_range,
    check_ray_address,
    check_seed,
    fail,
    percent,
    say,
    split,
)
from pivotctl.specs import Overrides

if TYPE_CHECKING:
    from pivotctl.presets import TrainConfig
    from pivotctl.seeds import SeedRun

FIXED_BY_RUN = ("preset", "actuator", "part", "scene", "backend", "observation", "smoothing", "robot", "envs", "seed",
                "out")
"""``train`` options that a resumed run takes from its run file."""


def train(
    ctx: typer.Context,
    preset: Annotated[str, typer.Option(help="Hyperparameters: {presets}.")] = "default",
    actuator: Annotated[str, typer.Option(help="Joint R actuation: {actuators} (position: as "
                                                "industrial robots take it).")] = "position",
    part: Annotated[str, typer.Option(help="Catalog part to train on.")] = "1",
    scene: SceneOption = None,
    backend: Annotated[str, typer.Option(help="Simulator backend ({backends}), or several "
                                               "comma-separated: the training envs take them in turn, the periodic "
                                               "evaluation takes each.")] = "mujoco",
    observation: Annotated[str, typer.Option(help="Observation mode: {observations} (the values "
                                                   "of each: policy.json's observation_layout).")] = "full",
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
    seeds: Annotated[str | None, typer.Option(help="Comma-separated seeds instead of --seed: a run folder each "
                                                   "(OUT/seedN with --out), and a summary across them.")] = None,
    executor: Annotated[str, typer.Option(help="With --seeds: local (one run after another) or ray (each run a "
                                               "Ray task of one CPU).")] = "local",
    address: Annotated[str | None, typer.Option(help="With --executor ray: the cluster's HOST:PORT (default: a "
                                                     "local Ray on 127.0.0.1, started for the runs).")] = None,
    as_json: JsonOption = False,
) -> None:
    """Learn pivoting with PPO: a run folder for eval, export and deploy.

    Ctrl-C saves a checkpoint that --resume continues from (exit code 130). The recipes of the
    example policies, randomized cells and the deployable one among them, are in docs/howto/train.md.

    Examples:

    \b
        pivotctl train
        pivotctl train --stop-at-success 0.9 --out runs/quick
        pivotctl train --actuator torque --preset scratch --out runs/torque
        pivotctl train --smoothing ruckig --preset smoothed
        pivotctl train --scene examples/part4.toml --part 4 --out runs/part4
        pivotctl train --backend mujoco,pybullet --out runs/both
        pivotctl train --resume runs/position-part1-seed0 --steps 3000000
        pivotctl train --seeds 0,1,2 --out runs/default
        pivotctl train --seeds 0,1,2,3 --executor ray --address 10.0.0.5:6379
    """
    _check_numbers(steps, envs, eval_every, checkpoint_every, eval_runs, seed, stop_at_success, eval_parts)
    seed_list = _check_seeds(ctx, seeds, resume, executor, address)
    backends_ = () if resume is not None else tuple(check_backends(backend))  # a resumed run's are its own
    overrides = {"total_steps": steps, "n_envs": envs, "eval_every": eval_every, "checkpoint_every": checkpoint_every,
                 "eval_parts": split(eval_parts, "--eval-parts"), "eval_runs": eval_runs,
                 "train_backends": backends_ if len(backends_) > 1 else None}
    from pivotctl.presets import PRESETS

    if resume is None:
        check_choice("preset", preset, tuple(PRESETS))
    from pivotctl import runs  # run folders and files (and numpy, with the robot limits): once the options are checked
    from pivotctl.presets import preset as make_preset
    from pivotctl.seeds import SeedRun
    from pivotctl.specs import resolve_spec

    with bad_input():
        if resume is not None:
            fixed = [name for name in FIXED_BY_RUN if _given(ctx, name)]
            if fixed:
                fail(f"--resume continues the run as it was made; drop {', '.join('--' + n.replace('_', '-') for n in fixed)}")
            runs.read_run_file(resume)  # a folder that is no run: refused before the training modules (torch) load
            from pivotctl.train import resume_settings  # torch and stable-baselines3: only for training

            spec, preset, config, seed = resume_settings(resume)
            config = dataclasses.replace(config, **{k: v for k, v in overrides.items() if v is not None})
            _check_intervals(config)
            runs.check_writable(resume)
            job = SeedRun(spec, preset, config, seed, resume, tuple(_command_line(ctx, explicit_only=True)),
                          stop_at_success)
            _train_one(job, resume=True, as_json=as_json)
            return
        spec = resolve_spec(None, Overrides(scene=scene, part=part, backend=backends_[0],
                                            actuator=actuator, observation=observation, smoothing=smoothing,
                                            robot=robot, parts=overrides["eval_parts"] or ()))
        config = make_preset(preset, **overrides)
        _check_intervals(config)
        shaping = "-ruckig" if spec.smoothing is not None else ""
        jobs = []
        for s in seed_list or [seed]:
            default = Path("runs") / f"{actuator}{shaping}-part{part}-seed{s}"
            run_dir = (out / f"seed{s}" if out else default) if seed_list else out or default
            runs.check_writable(run_dir)
            if not runs.lock_named(run_dir):  # here before torch loads; training checks again under the run's lock
                runs.check_claimable(run_dir)
            command = _command_line(ctx, {"seed": s, "out": str(run_dir), "seeds": None, "executor": None, "address": None})
            jobs.append(SeedRun(spec, preset, config, s, run_dir, tuple(command), stop_at_success))
        if seed_list is None:
            _train_one(jobs[0], resume=False, as_json=as_json)
        else:
            _train_seeds(jobs, executor, address, out, as_json)


def _train_one(job: SeedRun, resume: bool, as_json: bool) -> None:
    """Train one run here, with its progress on stderr; report it, and exit 130 if interrupted."""
    from rich.console import Console

    from pivotctl import runs
    from pivotctl.train import TrainingError
    from pivotctl.train import train as run_training

    try:
        result = run_training(job.spec, job.preset, job.config, job.seed, job.run_dir, resume=resume,
                              console=Console(stderr=True), command=list(job.command),
                              stop_at_success=job.stop_at_success)
    except TrainingError as exc:
        typer.echo(f"pivotctl: {exc}", err=True)
        raise typer.Exit(1) from None
    except KeyboardInterrupt:  # before learning began (demonstrations, cloning): nothing to checkpoint yet
        kept = (f"{job.run_dir} is as it was; --resume {job.run_dir} continues from its last checkpoint" if resume
                else f"nothing was kept ({job.run_dir} holds no run)")
        typer.echo(f"pivotctl: interrupted before training began; {kept}", err=True)
        raise typer.Exit(130) from None
    if as_json:
        typer.echo(jsonout.dumps(dataclasses.asdict(result)))
    else:
        latest = result.latest_eval
        say(f"{result.status}: {result.steps_done:,} steps in {result.wall_time:.0f} s -> {result.run_dir}")
        if latest:
            say(f"latest evaluation: success {latest['success_rate']:.0%}, mean |error| "
                f"{latest['mean_abs_error']:.2f} deg, drops {latest['drop_rate']:.0%}")
        if (note := best_note(job.run_dir, runs.evaluation_scores(job.run_dir))) is not None:
            say(note)
    if result.status == "interrupted":
        typer.echo(f"pivotctl: interrupted at step {result.steps_done:,}; checkpoint saved, --resume {result.run_dir} "
                   "continues", err=True)
        raise typer.Exit(130)  # like a shell's Ctrl-C


def best_note(run_dir: Path, history: Sequence[tuple[int, float, float]]) -> str | None:
    """The line that sends a run's user to ``best.zip`` when an evaluation before the last beat the last, as
    training ranks them (:func:`pivotctl.runs.score`, the first of equals kept); None where the last is the
    best. ``history`` is each evaluation's (step, success rate, mean |error|), in order."""
    from pivotctl import runs

    if not history:
        return None
    step, success, error = best = max(history, key=runs.score)
    if runs.score(best) <= runs.score(history[-1]):
        return None
    return (f"best evaluation: success {success:.0%}, mean |error| {error:.2f} deg at step {step:,}: use "
            f"{run_dir / runs.BEST} ({run_dir / runs.POLICY} is the latest)")


def _train_seeds(jobs: list[SeedRun], executor: str, address: str | None, out: Path | None, as_json: bool) -> None:
    """Train every seed here one after another, or as Ray tasks; report each and the summary across them."""
    from rich.console import Console

    from pivotctl import cluster, seeds

    results: dict[int, object] = {}

    def finished(i: int, result) -> None:
        results[i] = result
        if not as_json:
            say(f"seed {jobs[i].seed}: {result.status} at {result.steps_done:,} steps, best success "
                f"{percent(result.best_success_rate)} -> {result.run_dir}")

    if not as_json:
        where = "as Ray tasks; a line as each ends" if executor == "ray" else "one after another"
        typer.echo(f"pivotctl: training {len(jobs)} seeds {where}", err=True)
    try:
        if executor == "ray":
            with cluster.session(address):
                cluster.run_all(seeds.train_seed, jobs, on_result=finished)
        else:
            for i, job in enumerate(jobs):
                finished(i, seeds.train_seed(job, Console(stderr=True, quiet=as_json)))
                if results[i].status == "interrupted":
                    break
    except KeyboardInterrupt:
        pass
    done = [jobs[i] for i in sorted(results)]
    _report_seeds(seeds.summary(done, [results[i] for i in sorted(results)]), out, as_json)
    stopped = len(done) < len(jobs) or any(results[i].status == "interrupted" for i in results)
    if stopped:
        typer.echo(f"pivotctl: interrupted with {len(done)} of {len(jobs)} seeds done; every run folder keeps its "
                   "last checkpoint, --resume DIR continues each", err=True)
        raise typer.Exit(130)


def _report_seeds(report: dict, out: Path | None, as_json: bool) -> None:
    """The summary across seeds: to OUT/summary.json, and as JSON or two lines."""
    if out is not None and report["seeds"]:
        from pivotctl.folders import atomic_write

        out.mkdir(parents=True, exist_ok=True)
        atomic_write(out / "summary.json", lambda tmp: tmp.write_text(jsonout.dumps(report, indent=2)))
    if as_json:
        typer.echo(jsonout.dumps(report))
        return
    for key, name in (("best_success_rate", "best"), ("last_success_rate", "last")):
        if report[key]:
            say(f"{name} evaluation over {len(report['seeds'])} seeds: success {report[key]['mean']:.1%} "
                f"(std {report[key]['std']:.1%})")


def _check_seeds(ctx: typer.Context, seeds: str | None, resume: Path | None, executor: str,
                 address: str | None) -> list[int] | None:
    """``--seeds`` as a list (None: one run, ``--seed``), checked with the options that go with it."""
    check_choice("executor", executor, ("local", "ray"))
    if seeds is None:
        if executor != "local" or address is not None:
            fail("--executor and --address run the seeds of --seeds; give --seeds")
        return None
    if resume is not None or _given(ctx, "seed"):
        fail("--seeds trains new runs, one per seed; drop " + ("--resume" if resume is not None else "--seed"))
    try:
        values = [int(item) for item in split(seeds, "--seeds") or ()]
    except ValueError:
        fail(f"--seeds must be whole numbers separated by commas, got {seeds!r}")
    if not values or len(set(values)) != len(values):
        fail(f"--seeds must name at least one seed, each once, got {seeds!r}")
    if len(values) > caps.SEEDS_MAX:
        fail(f"--seeds names {len(values)} seeds; at most {caps.SEEDS_MAX} are trained at once")
    check_ray_address(address)
    for value in values:
        check_seed(value)
    return values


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
    if eval_parts is not None and not split(eval_parts, "--eval-parts"):
        fail(f"--eval-parts {eval_parts!r} names no part")


def _check_intervals(config: TrainConfig) -> None:
    """At most :data:`caps.INTERVALS_MAX` periodic evaluations and checkpoints in a run."""
    from pivotctl.presets import too_many_intervals

    if (excess := too_many_intervals(config)) is not None:
        name, every = excess
        fail(f"--{name.replace('_', '-')} {every} makes more than {caps.INTERVALS_MAX} of them in {config.total_steps} steps")


def _given(ctx: typer.Context, name: str) -> bool:
    """Whether option ``name`` was given on the command line (typer vendors click, so by the source's name)."""
    source = ctx.get_parameter_source(name)
    return source is not None and source.name == "COMMANDLINE"


def _command_line(ctx: typer.Context, replace: dict | None = None, explicit_only: bool = False) -> list[str]:
    """The invocation as an equivalent command line for run files: every option spelt out (with the
    values in ``replace``; None drops an option), or with ``explicit_only`` just those given (a
    resume, whose other options come from the run)."""
    words = ["pivotctl", ctx.info_name or ""]
    flags = {param.name: param.opts[0] for param in ctx.command.params}
    for name, value in (ctx.params | (replace or {})).items():
        if explicit_only and not _given(ctx, name):
            continue
        if isinstance(value, bool):
            words += [flags[name]] if value else []
        elif value is not None:
            words += [flags[name], str(value)]
    return words
