"""The ``pivotctl`` command line.

Exit codes: 0 success, 1 a requested gate failed, 2 bad input (one line on stderr, no traceback).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import itertools
import json
import math
import reprlib
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

import backends
import pivotctl
from pivotctl import caps, jsonout, runs
from pivotctl.commands.common import JsonOption, fail
from pivotctl.commands.export import export as export_command
from pivotctl.deploy import DeployReport, MockSetup, describe, mock_deploy
from pivotctl.env import TargetError
from pivotctl.parity import compare as compare_backends
from pivotctl.plots import ERROR_FIGURE, error_rows, error_vs_target, errors_by_part, errors_by_policy, reward_curves
from pivotctl.policy import LearnedPolicy, PolicyError, check_contract, load_policy
from pivotctl.presets import PRESETS, TrainConfig
from pivotctl.presets import preset as make_preset
from pivotctl.recording import Recording, RecordingError
from pivotctl.rollout import rollout as run_rollout
from pivotctl.rules import OBSERVATION_MODES
from pivotctl.runs import EnvSpec, RunError
from pivotctl.scene import Scene, SceneError, load_scene, scene_from_dict, scene_to_dict
from pivotctl.scripted import ScriptedController
from pivotctl.sweep import SCRIPTED, SweepError, cells, parse_targets, summary, sweep
from robots import DRIVERS
from robots.limits import UNITS, LimitsError, load_limits
from robots.mock import HISTORY

app = typer.Typer(
    help="Teach industrial robots in-hand pivoting: simulate, train, evaluate and deploy.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
console = Console()
CONTROLLERS = ("policy", "scripted")
DEPENDENCIES = ("mujoco", "pybullet", "gymnasium", "stable-baselines3", "torch", "onnxruntime", "ruckig", "rerun-sdk",
                "typer", "rich", "numpy", "matplotlib")

SceneOption = Annotated[Path | None, typer.Option("--scene", help="TOML file overriding the default cell.")]
RobotOption = Annotated[Path | None, typer.Option("--robot", help="TOML robot limits (default: the built-in wrist "
                                                                   "and gripper at 500 Hz).")]
SmoothingOption = Annotated[str, typer.Option(help="Setpoint shaping: none (each action at once, as in the paper) "
                                                  "or ruckig (as on the robot).")]
SMOOTHINGS = ("none", "ruckig")
BelievedOption = Annotated[Path | None, typer.Option("--controller-scene", help="TOML file: the cell the controller "
                                                    "believes, where the evaluated one differs (the scripted controller "
                                                    "tunes its grip for it; a learned policy is told its part). "
                                                    "Default: the evaluated cell, an oracle.")]
RecordOption = Annotated[Path | None, typer.Option("--record", help="Write the rollout to this Rerun .rrd file "
                                                                     "(open it with: rerun FILE.rrd).")]


@contextlib.contextmanager
def bad_input() -> Iterator[None]:
    """Turn the errors that mean "bad input" into one line and exit code 2."""
    try:
        yield
    except (SceneError, TargetError, RunError, PolicyError, SweepError, LimitsError, RecordingError,
            backends.UnknownBackendError) as exc:
        fail(str(exc))


def _check_choice(kind: str, value: str, choices: tuple[str, ...] | list[str]) -> str:
    if value not in choices:
        fail(f"unknown {kind} {value!r}; choose from {', '.join(choices)}")
    return value


def _check_range(name: str, value: float | None, low: float, high: float) -> None:
    """Refuse option ``name`` unless ``low <= value <= high`` (NaN too; None is an option not given)."""
    if value is not None and not low <= value <= high:
        def show(bound: float) -> str:
            return f"{bound:,}" if isinstance(bound, int) else f"{bound:g}"

        fail(f"{name} must be between {show(low)} and {show(high)}, got {value}")


def _check_seed(seed: int) -> None:
    """One seed range for every command (see :data:`pivotctl.caps.SEED_MAX`)."""
    _check_range("--seed", seed, 0, caps.SEED_MAX)


def _check_named(option: str, name: str | None) -> None:
    """Refuse an empty name for ``option`` (None: not given, the default applies)."""
    if name is not None and not name.strip():
        fail(f"{option} is empty; name one")


def _check_creatable(option: str, path: Path, folder: bool, parents: bool = True) -> None:
    """Refuse ``path`` unless a folder (``folder``) or a file can be written there, before any work starts.

    The check makes what is missing (the parent folders too, if ``parents``) and a probe file, then
    removes all of it, so that a refused command leaves nothing behind.
    """
    missing = list(itertools.takewhile(lambda p: not p.exists(), [path, *path.parents]))
    if not parents and len(missing) > 1:
        fail(f"cannot write {option} {path}: the folder {path.parent} does not exist")
    made: list[Path] = []
    try:
        for d in reversed(missing if folder else missing[1:]):
            d.mkdir()
            made.append(d)
        if path.exists() and path.is_dir() != folder:
            fail(f"{option} {path} is {'not a folder' if folder else 'a folder'}")
        if path.exists() and not folder and not path.is_file():
            fail(f"{option} {path} is not a regular file")
        probe = path / ".pivotctl-write-test" if folder else path
        if probe.exists():
            probe.open("ab").close()
        else:
            probe.touch(exist_ok=False)
            probe.unlink()
    except OSError as exc:
        fail(f"cannot write {option} {path}: {exc.strerror or exc}")
    finally:
        for d in reversed(made):
            with contextlib.suppress(OSError):
                d.rmdir()


def _smoothing(choice: str, robot: Path | None, scene: Scene) -> dict | None:
    """The robot limits of ``--smoothing ruckig`` as run-file tables, or None for ``none``."""
    _check_choice("smoothing", choice, SMOOTHINGS)
    if choice == "none":
        if robot is not None:
            fail("--robot sets the limits of --smoothing ruckig; give both or neither")
        return None
    return load_limits(robot, scene).to_dict()


def _record_folder(folder: Path | None) -> str | None:
    """``eval --record``'s folder, checked to be writable before the sweep starts."""
    if folder is None:
        return None
    _check_creatable("--record", folder, folder=True)
    return str(folder)


def _split(text: str | None) -> tuple[str, ...] | None:
    """A comma-separated option as a tuple of its items (None if not given)."""
    return None if text is None else tuple(item.strip() for item in text.split(",") if item.strip())


def _check_rrd(path: Path | None) -> None:
    """``--record``'s file: a .rrd that can be written (checked before the rollout starts)."""
    if path is None:
        return
    if path.suffix != ".rrd":
        fail(f"--record must name a .rrd file, got {path}")
    _check_creatable("--record", path, folder=False)


def _versions() -> dict[str, str]:
    versions = {"pivotctl": pivotctl.__version__}
    for name in DEPENDENCIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


@app.command()
def info(scene: SceneOption = None, as_json: JsonOption = False) -> None:
    """Show the cell, the part catalog, the backends and the installed versions.

    Examples:

        pivotctl info

        pivotctl info --scene my_cell.toml --json
    """
    with bad_input():
        cell = load_scene(scene)
    report = {"scene": scene_to_dict(cell), "backends": backends.names(), "env_id": pivotctl.ENV_ID,
              "versions": _versions()}
    if as_json:
        typer.echo(jsonout.dumps(report))
        return
    for section in ("arm", "gripper", "contact", "sim", "task", "randomize"):
        table = Table(title=section, show_header=False, title_justify="left")
        for key, value in report["scene"][section].items():
            table.add_row(key, str(value))
        console.print(table)
    parts = Table("part", "length m", "width m", "thickness m", "mass kg", "grasp from top m", title="parts",
                  title_justify="left")
    for name, part in cell.parts.items():
        parts.add_row(name, *(str(v) for v in dataclasses.astuple(part)))
    console.print(parts)
    console.print(f"backends: {', '.join(report['backends'])}    env id: {pivotctl.ENV_ID}")
    console.print("versions: " + ", ".join(f"{k} {v}" for k, v in report["versions"].items()))


@app.command()
def rollout(
    policy: Annotated[Path | None, typer.Argument(help="Run folder, policy .zip or exported folder (with "
                                                       "--controller policy).")] = None,
    target: Annotated[float, typer.Option(help="Target angle of the part relative to the gripper, deg.")] = 30.0,
    controller: Annotated[str | None, typer.Option(help=f"Who acts: {', '.join(CONTROLLERS)} (default: policy if a "
                                                        "POLICY is given, else scripted).")] = None,
    backend: Annotated[str, typer.Option(help="Simulator backend.")] = "mujoco",
    part: Annotated[str | None, typer.Option(help="Catalog part held (1, 2, 3 or one from --scene; default: the "
                                                  "policy's, else 1).")] = None,
    scene: SceneOption = None,
    smoothing: Annotated[str | None, typer.Option(help="Setpoint shaping: none (each action at once, as in the "
                                                       "paper) or ruckig (as on the robot); default: the policy's, "
                                                       "else none.")] = None,
    robot: RobotOption = None,
    controller_scene: BelievedOption = None,
    seed: Annotated[int, typer.Option(help="Seed of the initial-state perturbation.")] = 0,
    record: RecordOption = None,
    as_json: JsonOption = False,
) -> None:
    """Run one episode towards a target angle and report final error, steps, success and drop.

    Examples:

        pivotctl rollout

        pivotctl rollout --controller scripted --target 25

        pivotctl rollout --target -30 --part 2 --backend mujoco --json

        pivotctl rollout --target 20 --smoothing ruckig --record pivot.rrd

        pivotctl rollout examples/policy-randomized/export --controller policy --target -25 --part 2

        pivotctl rollout --scene examples/held_out.toml --controller-scene my_cell.toml --target 30
    """
    _check_named("--controller", controller)
    controller = _check_choice("controller", controller or ("policy" if policy else SCRIPTED), CONTROLLERS)
    _check_choice("backend", backend, backends.names())
    _check_seed(seed)
    _check_named("--part", part)
    with bad_input():
        spec, actor = _rollout_setup(policy, controller, scene, part, backend, smoothing, robot)
        part, cell = spec.part, scene_from_dict(spec.scene)
        believed = _believed(controller_scene, [part])
        env = spec.make(believed=None if believed is None else scene_to_dict(believed))
        env.check_target(target)
        _check_rrd(record)
        recording = Recording(record, "rollout") if record else None
        trace = recording.trace("rollout", cell, part) if recording else None
        result = run_rollout(env, actor or ScriptedController.for_env(env, believed), target, seed=seed, trace=trace)
        if recording:
            recording.close()
    smoothing = "none" if spec.smoothing is None else "ruckig"
    report = {"controller": controller, "controller_scene": _believed_name(controller_scene), "backend": backend,
              "part": part, "smoothing": smoothing, "seed": seed} | result.as_dict()
    if as_json:
        typer.echo(jsonout.dumps(report))
        return
    table = Table(show_header=False)
    for key, value in report.items():
        table.add_row(key, f"{value:.3f}" if isinstance(value, float) else str(value))
    console.print(table)


def _believed(path: Path | None, parts: list[str]) -> Scene | None:
    """``--controller-scene``: the cell the controller believes, holding each of ``parts``; None: the evaluated one."""
    if path is None:
        return None
    believed = load_scene(path)
    for name in parts:
        if name not in believed.parts:
            fail(f"--controller-scene {path} has no part {name!r} (it has {', '.join(sorted(believed.parts))})")
    return believed


def _believed_name(path: Path | None) -> str:
    """How a report names the cell the controller believed."""
    return "oracle (the evaluated cell)" if path is None else str(path)


def _rollout_setup(policy: Path | None, controller: str, scene: Path | None, part: str | None, backend: str,
                   smoothing: str | None, robot: Path | None) -> tuple[EnvSpec, LearnedPolicy | None]:
    """The env of ``rollout`` and the learned policy that acts in it (None: the scripted controller)."""
    if controller == SCRIPTED:
        if policy is not None:
            fail("a POLICY acts with --controller policy; drop it for --controller scripted")
        cell = load_scene(scene)
        return EnvSpec(scene=scene_to_dict(cell), part=part or "1", backend=backend,
                       smoothing=_smoothing(smoothing or "none", robot, cell)), None
    if policy is None:
        fail("--controller policy needs a POLICY (run folder, policy .zip or exported folder)")
    learned = load_policy(policy)
    spec = dataclasses.replace(learned.spec, backend=backend, part=part or learned.spec.part)
    if scene is not None:
        spec = dataclasses.replace(spec, scene=scene_to_dict(load_scene(scene)))
    if smoothing is not None or robot is not None:
        spec = dataclasses.replace(spec, smoothing=_smoothing(smoothing or "ruckig", robot, scene_from_dict(spec.scene)))
    scene_from_dict(spec.scene).part(spec.part)
    check_contract(learned, spec)
    return spec, learned


@app.command()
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
    steps: Annotated[int | None, typer.Option(help="Total env steps (the preset's by default).")] = None,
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

        pivotctl train

        pivotctl train --actuator torque --steps 2000000 --out runs/torque

        pivotctl train --smoothing ruckig --preset smoothed --stop-at-success 0.8

        pivotctl train --preset randomized --scene examples/randomized.toml --observation part

        pivotctl train --backend mujoco,pybullet --scene examples/randomized.toml --observation part

        pivotctl train --preset deploy --scene examples/randomized.toml --observation integral --smoothing ruckig \\
            --backend mujoco,pybullet --out runs/deploy

        pivotctl train --resume runs/position-part1-seed0 --steps 3000000
    """
    from pivotctl.train import TrainingError, resume_settings  # torch and stable-baselines3: only for training
    from pivotctl.train import train as run_training

    for name, value, most in (("--steps", steps, caps.TRAIN_STEPS_MAX), ("--envs", envs, caps.ENVS_MAX),
                              ("--eval-every", eval_every, caps.TRAIN_STEPS_MAX),
                              ("--checkpoint-every", checkpoint_every, caps.TRAIN_STEPS_MAX),
                              ("--eval-runs", eval_runs, caps.RUNS_PER_CELL_MAX)):
        if value is not None and value < 1:
            fail(f"{name} must be a positive whole number, got {value}")
        _check_range(name, value, 1, most)
    _check_seed(seed)
    if stop_at_success is not None and not 0 < stop_at_success <= 1:
        fail(f"--stop-at-success must be in (0, 1], got {stop_at_success}")
    if eval_parts is not None and not _split(eval_parts):
        fail(f"--eval-parts {eval_parts!r} names no part")
    backends_ = _split(backend) or ()
    overrides = {"total_steps": steps, "n_envs": envs, "eval_every": eval_every, "checkpoint_every": checkpoint_every,
                 "eval_runs": eval_runs, "eval_parts": _split(eval_parts),
                 "train_backends": backends_ if len(backends_) > 1 else None}
    with bad_input():
        if resume is not None:
            fixed = [name for name in _FIXED_BY_RUN if _given(ctx, name)]
            if fixed:
                fail(f"--resume continues the run as it was made; drop {', '.join('--' + n.replace('_', '-') for n in fixed)}")
            spec, preset, config, seed = resume_settings(resume)
            config = dataclasses.replace(config, **{k: v for k, v in overrides.items() if v is not None})
            run_dir = resume
            _check_writable(run_dir)
        else:
            _check_choice("preset", preset, tuple(PRESETS))
            for name in backends_[1:]:
                _check_choice("backend", name, backends.names())
            spec = _new_spec(scene, part, backends_[0] if backends_ else backend, actuator, observation, smoothing, robot,
                             overrides["eval_parts"] or ())
            config = make_preset(preset, **overrides)
            shaping = "-ruckig" if spec.smoothing is not None else ""
            run_dir = out or Path("runs") / f"{actuator}{shaping}-part{part}-seed{seed}"
            _check_writable(run_dir)  # a folder that holds a run is refused under its lock, by training
        _check_intervals(config)
        try:
            result = run_training(spec, preset, config, seed, run_dir, resume=resume is not None,
                                  command=_command_line(ctx, explicit_only=resume is not None),
                                  stop_at_success=stop_at_success)
        except TrainingError as exc:
            typer.echo(f"pivotctl: {exc}", err=True)
            raise typer.Exit(1) from None
    if as_json:
        typer.echo(jsonout.dumps(dataclasses.asdict(result)))
    else:
        latest = result.latest_eval
        console.print(f"{result.status}: {result.steps_done:,} steps in {result.wall_time:.0f} s -> {result.run_dir}")
        if latest:
            console.print(f"latest evaluation: success {latest['success_rate']:.0%}, mean |error| "
                          f"{latest['mean_abs_error']:.2f} deg, drops {latest['drop_rate']:.0%}")
    if result.status == "interrupted":
        raise typer.Exit(130)  # like a shell's Ctrl-C; the checkpoint is saved and --resume continues


def _check_intervals(config: TrainConfig) -> None:
    """At most :data:`caps.INTERVALS_MAX` periodic evaluations and checkpoints in a run."""
    for name, every in (("--eval-every", config.eval_every), ("--checkpoint-every", config.checkpoint_every)):
        if config.total_steps / every > caps.INTERVALS_MAX:
            fail(f"{name} {every} makes more than {caps.INTERVALS_MAX} of them in {config.total_steps} steps")


def _new_spec(scene: Path | None, part: str, backend: str, actuator: str, observation: str, smoothing: str,
              robot: Path | None, eval_parts: tuple[str, ...]) -> EnvSpec:
    """The env of a new training run, every choice checked."""
    _check_choice("actuator", actuator, backends.ACTUATORS)
    _check_choice("backend", backend, backends.names())
    _check_choice("observation", observation, OBSERVATION_MODES)
    cell = load_scene(scene)
    for name in (part, *eval_parts):
        cell.part(name)
    if smoothing == "ruckig" and actuator != "position":
        fail("--smoothing ruckig shapes position setpoints; it needs --actuator position")
    return EnvSpec(scene=scene_to_dict(cell), part=part, backend=backend, actuator=actuator,
                   observation=observation, smoothing=_smoothing(smoothing, robot, cell))


_FIXED_BY_RUN = ("preset", "actuator", "part", "scene", "backend", "observation", "smoothing", "robot", "envs", "seed",
                 "out")
"""``train`` options that a resumed run takes from its run file."""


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


def _check_writable(run_dir: Path) -> None:
    """Refuse, in one line and before any work, a run folder that cannot be written to (nothing is created)."""
    try:
        runs.check_writable(run_dir)
    except RunError as exc:
        fail(str(exc))


@app.command()
def plot(
    sources: Annotated[list[Path], typer.Argument(help="Run folders, or eval --out folders.", metavar="SOURCE...")],
    out: Annotated[Path | None, typer.Option(help="PNG file to write.")] = None,
    label: Annotated[list[str] | None, typer.Option(help="Legend label per source, in order (repeat).")] = None,
    part: Annotated[str, typer.Option(help="The part whose errors to compare (eval results only), or 'all' for "
                                            "a row per evaluation with a series per part (Fig. 4 each).")] = "1",
) -> None:
    """Compare training runs (the paper's Fig. 2) or evaluations (its Fig. 3) on one plot.

    Run folders give the mean reward per episode against env steps (default out reward_curves.png);
    folders written by ``pivotctl eval --out`` give the final error against target, the success
    zone shaded, one series per evaluation and a panel per backend (default out error_vs_target.png).

    Examples:

        pivotctl plot runs/position-part1-seed0 runs/torque-part1-seed0 --out fig2.png

        pivotctl plot runs/a runs/b --label position --label torque

        pivotctl plot evals/position evals/torque --label position --label torque --out fig3.png

        pivotctl plot evals/paper evals/randomized --part all --out fig4_compared.png
    """
    if label and len(label) != len(sources):
        fail(f"give one --label per source ({len(sources)}), got {len(label)}")
    evaluations = [(s / "results.json").is_file() for s in sources]
    if any(evaluations) and not all(evaluations):
        fail("give either run folders or eval results folders, not both")
    out = out or Path("error_vs_target.png" if all(evaluations) else "reward_curves.png")
    if out.suffix.lower() != ".png":
        fail(f"--out must name a .png file, got {out}")
    _check_creatable("--out", out, folder=False, parents=False)
    with bad_input():
        try:
            if all(evaluations):
                reports = [_read_results(s) for s in sources]
                labels = label or [str(s) for s in sources]
                if part == "all":
                    rows = {name: errors_by_part(report) for name, report in zip(labels, reports, strict=True)}
                    if not all(rows.values()):
                        fail("an evaluation to plot has no cells")
                    path = error_rows(rows, out, "Final error on each part")
                else:
                    panels = errors_by_policy(reports, labels, part)
                    if not panels:
                        fail(f"none of the evaluations covers part {part!r}")
                    path = error_vs_target(panels, out, f"Final error on part {part}")
            else:
                for run_dir in sources:
                    runs.read_run_file(run_dir)
                path = reward_curves(sources, out, labels=label)
        except OSError as exc:
            fail(f"cannot write {out}: {exc.strerror or exc}")
    console.print(f"wrote {path}")


def _read_results(folder: Path) -> dict:
    """The report in an eval results folder, its cells checked to be plottable (missing values as NaN)."""
    try:
        report = json.loads((folder / "results.json").read_text())
        cells = report["cells"]
        if not isinstance(cells, list) or not all(isinstance(c, dict) for c in cells):
            raise ValueError("its cells are not a list of tables")
        for cell in cells:
            if not (isinstance(cell.get("backend"), str) and isinstance(cell.get("part"), str)):
                raise ValueError("a cell lacks its backend or part name")
            for key, (low, high) in _RESULT_RANGES.items():
                value = cell.get(key, 0.0) if key == "drop_rate" else cell[key]
                number = isinstance(value, int | float) and not isinstance(value, bool)
                if key != "target" and (value is None or number and math.isnan(value)):
                    cell[key] = math.nan
                elif not (number and low <= value <= high):
                    raise ValueError(f"a cell's {key} is {reprlib.repr(value)}, not a number in [{low:g}, {high:g}]")
        return report
    except (OSError, ValueError, KeyError, TypeError, RecursionError) as exc:
        fail(f"{folder / 'results.json'} is not a readable eval result: {exc}")


_RESULT_RANGES = {"target": (-180.0, 180.0), "error_mean": (-180.0, 180.0), "error_std": (0.0, 360.0),
                  "drop_rate": (0.0, 1.0)}
"""What the numbers of an eval result's cell can be (errors are wrapped to +-180 deg); null stands for NaN."""


@app.command()
def parity(
    part: Annotated[str, typer.Option(help="Catalog part held (1, 2, 3 or one from --scene).")] = "1",
    scene: SceneOption = None,
    as_json: JsonOption = False,
) -> None:
    """Play the standard grip manoeuvres on MuJoCo and PyBullet and compare the part's angle.

    Per manoeuvre (hold, swing, loose, open): the RMS difference of the part-angle trajectories while
    both simulators hold the part, the difference of the final angles, and whether each held it.

    Examples:

        pivotctl parity

        pivotctl parity --part 3 --json
    """
    with bad_input():
        report = compare_backends(load_scene(scene), part)
    if as_json:
        typer.echo(jsonout.dumps(dataclasses.asdict(report)))
        return
    first, second = report.backends
    table = Table("manoeuvre", "RMS diff deg", "steps", f"final {first}", f"final {second}", "final diff",
                  f"held {first}", f"held {second}", title=f"part {report.part}: {second} against {first} (angles in deg)")
    for m in report.manoeuvres:
        rms = "-" if m.rms_difference is None else f"{m.rms_difference:.3f}"
        table.add_row(m.manoeuvre, rms, str(m.compared_steps), f"{m.final_angle[first]:+.2f}", f"{m.final_angle[second]:+.2f}",
                      f"{m.final_difference:+.2f}", str(m.held[first]), str(m.held[second]))
    console.print(table)
    console.print("RMS over the steps in which both held the part; after a drop the part falls or lies on the floor.")


@app.command("eval")
def eval_command(
    policy: Annotated[Path | None, typer.Argument(help="Run folder, policy .zip or exported folder (omit with "
                                                               "--controller scripted).")] = None,
    controller: Annotated[str, typer.Option(help="policy (the POLICY given) or scripted.")] = "policy",
    backend: Annotated[str, typer.Option(help="mujoco, pybullet or all.")] = "mujoco",
    parts: Annotated[str, typer.Option(help="Comma-separated catalog parts.")] = "1",
    targets: Annotated[str, typer.Option(help="start:stop:step or a comma-separated list, deg.")] = "-40:40:10",
    runs: Annotated[int, typer.Option(help="Seeded runs per target x part x backend.")] = 10,
    seed: Annotated[int, typer.Option(help="Seed of the sweep's initial-state perturbations.")] = 0,
    workers: Annotated[int, typer.Option(help="Worker processes; results do not depend on it.")] = 1,
    scene: Annotated[Path | None, typer.Option(help="TOML file: the cell to evaluate in (default: the policy's own).")] = None,
    actuator: Annotated[str | None, typer.Option(help="position or torque (default: the policy's own).")] = None,
    observation: Annotated[str | None, typer.Option(help="paper, full, part or command (default: the policy's own).")] = None,
    smoothing: Annotated[str | None, typer.Option(help="none or ruckig setpoint shaping (default: the policy's own).")] = None,
    robot: RobotOption = None,
    ignore_contract: Annotated[bool, typer.Option(help="Go on when the setup does not match the policy's contract.")] = False,
    controller_scene: BelievedOption = None,
    out: Annotated[Path | None, typer.Option(help="Folder for results.json, results.csv and error_vs_target.png.")] = None,
    record: Annotated[Path | None, typer.Option(help="Folder for Rerun recordings, one .rrd file per cell.")] = None,
    record_every: Annotated[int, typer.Option(help="With --record: record runs 0, K, 2K, ... of each cell.")] = 1,
    min_success: Annotated[float | None, typer.Option(help="Exit 1 if overall success is below this (0-1).")] = None,
    as_json: JsonOption = False,
) -> None:
    """Sweep targets x parts x backends and report success, drops and errors per cell.

    A policy runs in the env its run file describes; --scene, --actuator and --observation change
    that setup, and a setup that breaks the policy's observation/action contract (observation,
    actuator, control step) is refused unless --ignore-contract is given.

    Examples:

        pivotctl eval examples/policy-randomized

        pivotctl eval examples/policy-randomized --backend all --parts 1,2,3 --runs 30 --workers 2 --out evals/ex

        pivotctl eval --controller scripted --min-success 0.9 --json

        pivotctl eval examples/policy-randomized --backend all --parts 1,2,3,4 --scene examples/held_out.toml

        pivotctl eval examples/policy-position-part1 --smoothing ruckig

        pivotctl eval examples/policy-position-part1 --targets -30,30 --record recordings --record-every 5

        pivotctl eval --controller scripted --scene examples/held_out.toml --controller-scene nominal.toml
    """
    _check_choice("controller", controller, ("policy", SCRIPTED))
    chosen = backends.names() if backend == "all" else [_check_choice("backend", backend, backends.names())]
    _check_eval_options(runs, workers, record_every, seed, min_success, parts)
    with bad_input():
        name, spec = _eval_setup(policy, controller, scene, actuator, observation, ignore_contract)
        if smoothing is not None or robot is not None:
            spec = dataclasses.replace(spec, smoothing=_smoothing(smoothing or "ruckig", robot, scene_from_dict(spec.scene)))
        if spec.smoothing is not None and spec.actuator != "position":
            fail("ruckig smoothing shapes position setpoints; this setup uses the torque actuator")
        catalog = scene_from_dict(spec.scene).parts
        wanted = list(_split(parts) or ())
        for p in wanted:
            if p not in catalog:
                fail(f"unknown part {p!r}; the scene has parts {', '.join(sorted(catalog))}")
        grid = parse_targets(targets)
        limit = scene_from_dict(spec.scene).arm.joint_limit_deg
        if any(abs(t) > limit for t in grid):
            fail(f"targets must lie within +-{limit} deg")
        believed = _believed(controller_scene, wanted)
        todo = cells(name, spec, chosen, wanted, grid, runs, seed, record=_record_folder(record), record_every=record_every,
                     believed=None if believed is None else scene_to_dict(believed))
        if out is not None:
            _check_creatable("--out", out, folder=True)
        results = sweep(todo, workers=workers)
    report = {"policy": name, "controller_scene": _believed_name(controller_scene), "runs": runs, "seed": seed,
              "summary": summary(results), "cells": [dataclasses.asdict(r) for r in results]}
    if out is not None:
        _write_results(out, report)
    if as_json:
        typer.echo(jsonout.dumps(report))
    else:
        _print_sweep(report)
    if min_success is not None and report["summary"]["success_rate"] < min_success:
        typer.echo(f"pivotctl: success {report['summary']['success_rate']:.1%} is below --min-success "
                   f"{min_success:.1%}", err=True)
        raise typer.Exit(1)


def _check_eval_options(runs: int, workers: int, record_every: int, seed: int, min_success: float | None,
                        parts: str) -> None:
    """``eval``'s numbers and part list, before anything is loaded."""
    for name, value in (("--runs", runs), ("--workers", workers), ("--record-every", record_every)):
        if value < 1:
            fail(f"{name} must be a positive whole number, got {value}")
    _check_range("--runs", runs, 1, caps.RUNS_PER_CELL_MAX)
    if workers > caps.workers_max():
        fail(f"--workers must be at most {caps.workers_max()}, the cores of this machine, got {workers}")
    _check_seed(seed)
    if min_success is not None and not 0 <= min_success <= 1:
        fail(f"--min-success must be in [0, 1], got {min_success}")
    if not _split(parts):
        fail(f"--parts {parts!r} names no part")


def _eval_setup(policy: Path | None, controller: str, scene: Path | None, actuator: str | None,
                observation: str | None, ignore_contract: bool) -> tuple[str, EnvSpec]:
    """Who acts (a policy's path or ``scripted``) and the env asked for, its contract checked."""
    if controller == SCRIPTED:
        if actuator or observation:
            fail("--actuator and --observation are for a learned policy; the scripted controller uses "
                 "position setpoints and full observations")
        return SCRIPTED, EnvSpec(scene=scene_to_dict(load_scene(scene)))
    if policy is None:
        fail("give a POLICY (run folder or .zip), or --controller scripted")
    learned = load_policy(policy)
    spec = learned.spec
    if scene is not None:
        spec = dataclasses.replace(spec, scene=scene_to_dict(load_scene(scene)))
    if actuator is not None:
        spec = dataclasses.replace(spec, actuator=_check_choice("actuator", actuator, backends.ACTUATORS))
    if observation is not None:
        spec = dataclasses.replace(spec, observation=_check_choice("observation", observation, OBSERVATION_MODES))
    for difference in check_contract(learned, spec, go_on=ignore_contract):
        typer.echo(f"pivotctl: warning: contract differs, going on as asked: {difference}", err=True)
    return str(learned.path), spec


@app.command()
def deploy(
    policy: Annotated[Path, typer.Argument(help="Run folder or policy .zip.")],
    target: Annotated[float, typer.Option(help="Target angle of the part relative to the gripper, deg.")] = 30.0,
    driver: Annotated[str, typer.Option(help=f"Robot driver: {', '.join(DRIVERS)}.")] = "mock",
    duration: Annotated[float | None, typer.Option(help="Give up after this many seconds (default: the episode "
                                                         "length the policy was trained with).")] = None,
    part: Annotated[str | None, typer.Option(help="Catalog part held (default: the policy's).")] = None,
    smoothing: Annotated[str, typer.Option(help="ruckig, or none to stream the policy's setpoints unshaped "
                                                "(a real controller refuses them).")] = "ruckig",
    robot: Annotated[Path | None, typer.Option("--robot", help="TOML robot limits (default: those the policy was "
                                                                "trained with, else the built-in ones).")] = None,
    plant: Annotated[str, typer.Option(help="Mock: the backend that simulates the robot and part.")] = "mujoco",
    realtime: Annotated[bool, typer.Option(help="Mock: run on the wall clock instead of in lock-step.")] = False,
    latency: Annotated[int, typer.Option(help="Mock: cycles from a setpoint to its effect.")] = 0,
    joint_noise: Annotated[float, typer.Option(help="Mock: noise of the measured arm angle (std, deg).")] = 0.0,
    sensor_noise: Annotated[float, typer.Option(help="Mock: noise of the part sensor (std, deg).")] = 0.0,
    sensor_delay: Annotated[int, typer.Option(help="Mock: cycles by which the part sensor lags.")] = 0,
    watchdog: Annotated[int, typer.Option(help="Mock: cycles without a setpoint before a protective stop.")] = 50,
    seed: Annotated[int, typer.Option(help="Seed of the start perturbation and the noise.")] = 0,
    ignore_contract: Annotated[bool, typer.Option(help="Go on when the run file's env does not match the policy's "
                                                       "contract.")] = False,
    record: RecordOption = None,
    as_json: JsonOption = False,
) -> None:
    """Pivot a part on a robot: the policy in closed loop through a position-streaming driver.

    Each control step the policy sees the measured joints and the part sensor; ruckig turns its
    actions into one limited setpoint per driver cycle. Ends on success (exit 0), timeout, a dropped
    part or a fault (exit 1: a protective stop, a reading that is not finite, a policy or smoother
    that fails; the reason in one line), or Ctrl-C or SIGTERM (exit 130). In every case the robot
    brakes to rest within its limits and the driver stops; the brake takes at most 2 s and ignores
    further Ctrl-C. A run file whose env no longer matches the policy's contract (observation,
    actuator, control step) is refused unless --ignore-contract is given.

    Examples:

        pivotctl deploy examples/policy-deploy/export --target 30

        pivotctl deploy examples/policy-deploy --target -20 --part 3 --realtime --latency 2 --json

        pivotctl deploy examples/policy-deploy/export --target 25 --record deploy.rrd

        pivotctl deploy runs/a --target 10 --plant pybullet --sensor-noise 0.2 --sensor-delay 5
    """
    _check_choice("driver", driver, DRIVERS)
    _check_choice("smoothing", smoothing, SMOOTHINGS)
    _check_choice("plant", plant, backends.names())
    setup = MockSetup(plant=plant, realtime=realtime, latency=latency, joint_noise=joint_noise,
                      sensor_noise=sensor_noise, sensor_delay=sensor_delay, watchdog=watchdog, seed=seed)
    _check_mock(setup)
    _check_named("--part", part)
    if duration is not None and not 0 < duration <= caps.DURATION_MAX_S:
        fail(f"--duration must be positive and at most {caps.DURATION_MAX_S:g} s, got {duration}")
    with bad_input():
        learned = load_policy(policy)
        spec = learned.spec
        for difference in check_contract(learned, spec, go_on=ignore_contract):
            typer.echo(f"pivotctl: warning: contract differs, going on as asked: {difference}", err=True)
        if spec.actuator != "position":
            fail(f"{learned.path} commands joint torques; a position-streaming robot takes position setpoints")
        cell = scene_from_dict(spec.scene)
        part = part or spec.part
        cell.part(part)
        lo, hi = spec.target_range
        if not lo <= target <= hi:
            fail(f"target {target} deg is outside the policy's target range [{lo}, {hi}] deg")
        _check_rrd(record)
        recording = Recording(record, "deploy") if record else None
        loop, arm = mock_deploy(learned, part, setup, robot, smoothing == "ruckig",
                                trace=recording.trace("deploy", cell, part) if recording else None)
    try:
        try:
            report = loop.run(target, duration or cell.task.max_steps * cell.sim.control_dt)
        finally:
            arm.close()
            if recording:
                recording.close()
    except Exception as exc:  # the loop reports its own faults; anything else is one line too, never a traceback
        typer.echo(f"pivotctl: fault: {describe(exc)}", err=True)
        raise typer.Exit(1) from None
    if spec.smoothing is None and smoothing == "ruckig":
        report.notes.append("the policy was trained without setpoint smoothing")
    if as_json:
        typer.echo(jsonout.dumps({"policy": str(learned.path), "part": part, "plant": plant} | report.as_dict()))
    else:
        _print_deploy(report)
    for line in report.faults:
        typer.echo(f"pivotctl: fault: {line}", err=True)
    if report.outcome == "interrupted":
        raise typer.Exit(130)
    if report.outcome != "success":
        raise typer.Exit(1)


def _check_mock(setup: MockSetup) -> None:
    """The mock robot's options, within the caps of :mod:`pivotctl.caps`."""
    for name, value in (("--latency", setup.latency), ("--sensor-delay", setup.sensor_delay),
                        ("--joint-noise", setup.joint_noise), ("--sensor-noise", setup.sensor_noise)):
        if not value >= 0:
            fail(f"{name} must be zero or positive, got {value}")
    if setup.watchdog < 1:
        fail(f"--watchdog must be at least 1 cycle, got {setup.watchdog}")
    if setup.sensor_delay >= HISTORY:
        fail(f"--sensor-delay must be below {HISTORY} cycles")
    _check_range("--latency", setup.latency, 0, caps.LATENCY_CYCLES_MAX)
    _check_range("--watchdog", setup.watchdog, 1, caps.WATCHDOG_CYCLES_MAX)
    _check_range("--joint-noise", setup.joint_noise, 0.0, caps.NOISE_DEG_MAX)
    _check_range("--sensor-noise", setup.sensor_noise, 0.0, caps.NOISE_DEG_MAX)
    _check_seed(setup.seed)


def _print_deploy(report: DeployReport) -> None:
    error = "-" if report.final_error is None else f"{report.final_error:+.2f} deg"
    when = "-" if report.time_to_success is None else f"{report.time_to_success:.2f} s"
    console.print(f"{report.outcome}: target {report.target:+.1f} deg, final error {error}, time to success {when}, "
                  f"{report.cycles} cycles")
    table = Table("joint", "max velocity", "max acceleration", "max jerk", title="streamed setpoints against the limits")
    for name, s in report.setpoints.items():
        peaks = (f"{s['max_' + k]:.4g} / {s['limit_' + k]:.4g}" for k in ("velocity", "acceleration", "jerk"))
        table.add_row(f"{name} ({UNITS[name]})", *peaks)
    console.print(table)
    t = report.timing
    if "median_us" in t:
        console.print(f"compute per cycle: median {t['median_us']:.1f} us, p99 {t['p99_us']:.1f} us, max {t['max_us']:.1f} us "
                      f"(period {t['period_us']:.0f} us); overruns {t['overruns']}, late cycles {t['late_cycles']}")
    for line in report.notes:
        console.print(f"note: {line}")


def _write_results(out: Path, report: dict) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(jsonout.dumps(report, indent=2))
        with (out / "results.csv").open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(report["cells"][0]))
            writer.writeheader()
            writer.writerows(report["cells"])
        name = report["policy"] if report["policy"] == SCRIPTED else Path(report["policy"]).parent.name
        error_vs_target(errors_by_part(report), out / ERROR_FIGURE, f"{name}: final error per part")
    except OSError as exc:
        fail(f"cannot write to {out}: {exc.strerror or exc}")


def _print_sweep(report: dict) -> None:
    table = Table("backend", "part", "target", "success", "drops", "error mean", "error std", "steps to success",
                  title=f"{report['policy']}: {report['runs']} runs per cell")
    for c in report["cells"]:
        steps = "-" if c["steps_to_success"] is None else f"{c['steps_to_success']:.0f}"
        table.add_row(c["backend"], c["part"], f"{c['target']:+.1f}", f"{c['success_rate']:.0%}",
                      f"{c['drop_rate']:.0%}", f"{c['error_mean']:+.2f}", f"{c['error_std']:.2f}", steps)
    console.print(table)
    s = report["summary"]
    line = f"success {s['success_rate']:.1%}; " + ", ".join(f"{b} {v:.1%}" for b, v in s["per_backend"].items())
    if "gap_pp" in s:
        line += f"; cross-simulator gap {s['gap_pp']:.1f} pp overall, {s['cell_gap_pp']:.1f} pp per cell"
    console.print(line)


app.command("export")(export_command)


def main() -> None:
    """Console-script entry point: click's own usage errors also come out as one line, exit code 2."""
    try:
        code = app(standalone_mode=False)
    except KeyboardInterrupt:
        typer.echo("pivotctl: interrupted", err=True)
        code = 130
    except Exception as exc:
        # typer vendors click, so its exception classes are matched by what they carry, not by import.
        if not (hasattr(exc, "format_message") and hasattr(exc, "exit_code")):
            raise
        if type(exc).__name__ == "NoArgsIsHelpError":
            exc.show()
        else:
            typer.echo(f"pivotctl: error: {exc.format_message()}", err=True)
        code = exc.exit_code
    raise SystemExit(code or 0)
