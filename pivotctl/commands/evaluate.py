"""``pivotctl eval``: a sweep of targets x parts x backends x seeded runs, with a table, JSON, files and a gate."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from pivotctl import caps, jsonout
from pivotctl.commands.common import (
    ERROR_FIGURE,
    RESULTS,
    BelievedOption,
    JsonOption,
    RobotOption,
    bad_input,
    believed_name,
    believed_scene,
    check_backends,
    check_choice,
    check_creatable,
    check_range,
    check_ray_address,
    check_seed,
    console,
    fail,
    progress_bar,
    say,
    split,
    warn_contract,
)
from pivotctl.commands.plot import PLOT_FIGURES, is_plot_figure
from pivotctl.specs import SMOOTHINGS, Overrides
from pivotctl.tunings import SCRIPTED

if TYPE_CHECKING:
    from pivotctl.policy import PolicyFiles
    from pivotctl.runs import EnvSpec
    from pivotctl.sweep import Cell, CellResult

EXECUTORS = ("local", "ray")
RESULTS_CSV = "results.csv"


def eval_command(
    policy: Annotated[Path | None, typer.Argument(metavar="POLICY", help="Run folder, policy .zip or exported folder "
                                                                         "(omit with --controller scripted).")] = None,
    controller: Annotated[str, typer.Option(help="policy (the POLICY given) or scripted.")] = "policy",
    backend: Annotated[str, typer.Option(help="{backends}, several comma-separated, or all.")] = "mujoco",
    parts: Annotated[str, typer.Option(help="Comma-separated catalog parts.")] = "1",
    targets: Annotated[str, typer.Option(help="start:stop:step or a comma-separated list, deg.")] = "-40:40:10",
    runs: Annotated[int, typer.Option(help="Seeded runs per target x part x backend.")] = 10,
    seed: Annotated[int, typer.Option(help="Seed of the sweep's initial-state perturbations.")] = 0,
    workers: Annotated[int, typer.Option(help="Worker processes (--executor local); results do not depend on it.")] = 1,
    executor: Annotated[str, typer.Option(help="local (worker processes here) or ray (each cell a Ray task of one "
                                               "CPU); results do not depend on it.")] = "local",
    address: Annotated[str | None, typer.Option(help="With --executor ray: the cluster's HOST:PORT (default: a "
                                                     "local Ray on 127.0.0.1, started for the sweep).")] = None,
    scene: Annotated[Path | None, typer.Option(help="TOML file: the cell to evaluate in (default: the policy's own).")] = None,
    actuator: Annotated[str | None, typer.Option(help="{actuators} (default: the policy's own).")] = None,
    observation: Annotated[str | None, typer.Option(help="{observations} (default: the "
                                                         "policy's own).")] = None,
    smoothing: Annotated[str | None, typer.Option(help=f"{' or '.join(SMOOTHINGS)} setpoint shaping (default: the "
                                                       "policy's own).")] = None,
    robot: RobotOption = None,
    ignore_contract: Annotated[bool, typer.Option(help="Go on when the setup does not match the policy's contract.")] = False,
    controller_scene: BelievedOption = None,
    out: Annotated[Path | None, typer.Option(help="Folder for results.json, results.csv and error_vs_target.png "
                                                  "(one that holds results is refused unless --force).")] = None,
    force: Annotated[bool, typer.Option(help="Replace the results in --out (a folder of eval's own; the figures "
                                             "plot drew there from them go too) and the recordings of the same "
                                             "cells in --record.")] = False,
    record: Annotated[Path | None, typer.Option(help="Folder for Rerun recordings, one .rrd file per cell.")] = None,
    record_every: Annotated[int, typer.Option(help="With --record: record runs 0, K, 2K, ... of each cell.")] = 1,
    min_success: Annotated[float | None, typer.Option(help="Exit 1 if overall success is below this (0-1).")] = None,
    as_json: JsonOption = False,
) -> None:
    """Sweep targets x parts x backends: success, drops, errors per cell.

    A policy runs in the env its run file describes; --scene, --actuator and --observation change
    that setup, and a setup that breaks the policy's observation/action contract (observation,
    actuator, control step) is refused unless --ignore-contract is given. The scripted controller
    tunes its grip for the cell it believes, by default the evaluated one: --controller-scene gives
    it another (examples/nominal.toml states the built-in cell, to believe it in a --scene that
    differs).

    Examples:

    \b
        pivotctl eval examples/policy-deploy
        pivotctl eval examples/policy-deploy --backend all --parts 1,2,3 --runs 30
        pivotctl eval examples/policy-deploy --workers 2 --out evals/deploy
        pivotctl eval --controller scripted --min-success 0.9 --json
        pivotctl eval examples/policy-deploy --scene examples/part4.toml --parts 4
        pivotctl eval examples/policy-deploy --scene examples/held_out.toml
        pivotctl eval examples/policy-position-part1 --smoothing ruckig
        pivotctl eval examples/policy-deploy --record recordings --record-every 5
        pivotctl eval --controller scripted --scene examples/held_out.toml
        pivotctl eval examples/policy-deploy/export --backend all --executor ray
    """
    from pivotctl import sweep

    check_choice("controller", controller, ("policy", SCRIPTED))
    _check_options(runs, workers, record_every, seed, min_success, parts)
    _check_executor(executor, workers, address)
    wanted = split(parts, "--parts") or ()
    with bad_input():
        grid = sweep.parse_targets(targets)
    chosen = check_backends(backend)
    with bad_input(), contextlib.ExitStack() as owned:
        found, spec = _setup(policy, controller, Overrides(scene=scene, actuator=actuator, observation=observation,
                                                           smoothing=smoothing, robot=robot, parts=wanted),
                             ignore_contract)
        name = SCRIPTED if found is None else str(found.path)
        _check_targets(spec, grid)
        believed = believed_scene(controller_scene, list(wanted))
        if record is not None:
            check_creatable("--record", record, folder=True)
        todo = sweep.cells(name, spec, chosen, wanted, grid, runs, seed, record=None if record is None else str(record),
                           record_every=record_every, believed=believed)
        if record is not None and not force and (taken := [c.recording for c in todo if (record / c.recording).exists()]):
            fail(f"--record {record} already holds {taken[0]}{f' and {len(taken) - 1} more' if len(taken) > 1 else ''} "
                 "of the recordings this sweep writes; give --force to replace them, or choose another --record")
        if out is not None and out.is_dir():
            _check_replaceable(out, force)  # before the policy loads: the folder made and locked as the sweep starts
        if found is not None:
            from pivotctl.policy import open_policy

            open_policy(found)  # the weights or the model, checked once every option is (each cell loads it again)
        if out is not None:
            owned.enter_context(_owned_out(out, force))
        results = _run(todo, workers, executor, address, quiet=as_json, record=record)
        report = {"policy": name, "controller_scene": believed_name(controller_scene), "runs": runs, "seed": seed,
                  "summary": sweep.summary(results), "cells": [dataclasses.asdict(r) for r in results]}
        if record is not None:
            report["recordings"] = str(record)
        if out is not None:
            _write_results(out, report)
    if as_json:
        typer.echo(jsonout.dumps(report))
    else:
        _print_sweep(report)
        _print_files(out, record, len(todo))
    if min_success is not None and report["summary"]["success_rate"] < min_success:
        typer.echo(f"pivotctl: success {report['summary']['success_rate']:.1%} is below --min-success "
                   f"{min_success:.1%}", err=True)
        raise typer.Exit(1)


def _check_targets(spec: EnvSpec, grid: list[float]) -> None:
    """``--targets``, checked against the joint limit of the scene of ``spec``."""
    limit = spec.scene.arm.joint_limit_deg
    if any(abs(t) > limit for t in grid):
        fail(f"targets must lie within +-{limit} deg")


def _print_files(out: Path | None, record: Path | None, cells: int) -> None:
    """Say where the results and the recordings went."""
    if out is not None:
        say(f"wrote {out / RESULTS}, {out / RESULTS_CSV} and {out / ERROR_FIGURE}")
    if record is not None:
        say(f"recorded {cells} cells to {record}/ (open one with: rerun {record}/FILE.rrd)")


def _run(todo: list[Cell], workers: int, executor: str, address: str | None, quiet: bool,
         record: Path | None) -> list[CellResult]:
    """The sweep on local workers or Ray, with a progress bar on stderr as its cells finish (none with
    ``quiet``); on Ctrl-C, one line saying what was kept (results are written once the sweep is complete)."""
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from pivotctl import sweep

    finished: list[int] = []
    columns = (TextColumn("[bold]cells"), BarColumn(bar_width=24), MofNCompleteColumn(), TimeElapsedColumn(),
               TimeRemainingColumn())
    try:
        with _executor(executor, address), progress_bar(*columns, disable=quiet) as progress:
            task = progress.add_task("cells", total=len(todo))

            def done(index: int, result: CellResult) -> None:
                finished.append(index)
                progress.advance(task)

            if executor == "local":
                return sweep.sweep(todo, workers=workers, on_result=done)
            from pivotctl import cluster

            return cluster.run_all(sweep.run_cell, todo, on_result=done)
    except KeyboardInterrupt:
        kept = f"; the recordings of those cells are in {record}/" if record is not None and finished else ""
        typer.echo(f"pivotctl: interrupted after {len(finished)} of {len(todo)} cells; no results were written{kept}",
                   err=True)
        raise typer.Exit(130) from None


def _executor(executor: str, address: str | None) -> contextlib.AbstractContextManager:
    """Ray for the sweep (connected before its progress bar shows, so that a refusal is the last line); nothing locally."""
    if executor == "local":
        return contextlib.nullcontext()
    from pivotctl import cluster

    return cluster.session(address)


def _check_executor(executor: str, workers: int, address: str | None) -> None:
    """``--executor`` with the options that belong to it."""
    check_choice("executor", executor, EXECUTORS)
    if executor == "ray" and workers != 1:
        fail("--workers sets local worker processes; with --executor ray the cluster's CPUs run the cells")
    if executor == "local" and address is not None:
        fail("--address names a Ray cluster; give it with --executor ray")
    check_ray_address(address)


def _check_options(runs: int, workers: int, record_every: int, seed: int, min_success: float | None,
                   parts: str) -> None:
    """``eval``'s numbers and part list, before anything is loaded."""
    for name, value in (("--runs", runs), ("--workers", workers), ("--record-every", record_every)):
        if value < 1:
            fail(f"{name} must be a positive whole number, got {value}")
    check_range("--runs", runs, 1, caps.RUNS_PER_CELL_MAX)
    if workers > caps.workers_max():
        fail(f"--workers must be at most {caps.workers_max()}, the cores of this machine, got {workers}")
    check_seed(seed)
    if min_success is not None and not 0 <= min_success <= 1:
        fail(f"--min-success must be in [0, 1], got {min_success}")
    if not split(parts, "--parts"):
        fail(f"--parts {parts!r} names no part")


def _setup(policy: Path | None, controller: str, overrides: Overrides,
           ignore_contract: bool) -> tuple[PolicyFiles | None, EnvSpec]:
    """Who acts (a policy's files, read as data; None: the scripted controller) and the env asked for, its
    contract checked."""
    from pivotctl.policy import check_contract, read_policy
    from pivotctl.specs import resolve_spec

    if controller == SCRIPTED:
        if overrides.actuator or overrides.observation:
            fail("--actuator and --observation are for a learned policy; the scripted controller uses "
                 "position setpoints and full observations")
        return None, resolve_spec(None, overrides)
    if policy is None:
        fail("give a POLICY (run folder, policy .zip or exported folder), or --controller scripted")
    found = read_policy(policy)
    spec = resolve_spec(found.spec, overrides)
    warn_contract(check_contract(found, spec, go_on=ignore_contract))
    return found, spec


def result_files() -> tuple[str, ...]:
    """What ``eval --out`` writes: the report, its table and the error plot."""
    return RESULTS, RESULTS_CSV, ERROR_FIGURE


@contextlib.contextmanager
def _owned_out(out: Path, force: bool) -> Iterator[None]:
    """``--out`` made if missing and locked for this sweep (one writer: a second eval is refused, as a
    second ``train`` is), from before the sweep until its results are written.

    Results there already are kept unless ``--force``, which replaces them only in a folder of eval's
    own (its result files, nothing else). On a refusal, an error or Ctrl-C, the folders made for it
    are removed again; the lock file, if this call made it, goes once released.
    """
    from pivotctl import runs
    from pivotctl.folders import missing_folders, remove_made

    if out.is_dir():
        _check_replaceable(out, force)  # refused before the lock is taken: the folder is left untouched
    check_creatable("--out", out, folder=True)
    made, lock = missing_folders(out), out / runs.LOCK
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        remove_made(made)
        fail(f"cannot write --out {out}: {exc.strerror or exc}")
    lock_made, locked, ok = not lock.exists(), False, False
    try:
        with runs.RunLock(out):
            locked = True  # the lock file is this call's to remove (if it made it): refused, it is another's
            _check_replaceable(out, force)  # again, now that no other eval writes there
            yield
            ok = True
    finally:
        remove_made([] if ok else made, files=[lock] if lock_made and locked else [])


def _check_replaceable(out: Path, force: bool) -> None:
    """Refuse an ``--out`` that holds results, unless ``force``; and with it, one that holds anything else too
    (but the figures ``pivotctl plot`` drew there from the results)."""
    from pivotctl import runs
    from pivotctl.folders import with_temporaries

    ours = set(with_temporaries(result_files()))
    held = {p.name for p in out.iterdir()} - {runs.LOCK}
    if held & ours:
        if not force:
            fail(f"{out} already holds results; give --force to replace them, or choose another --out")
        if others := sorted(name for name in held - ours if not is_plot_figure(out / name)):
            fail(f"--out {out} holds files eval does not write ({', '.join(others[:5])}); "
                 "--force replaces results only in a folder of eval's own: choose another --out")


def _write_results(out: Path, report: dict) -> None:
    """results.json, results.csv and the error plot in ``out``: each written beside its place and all
    moved there once every one is written, so a full disk leaves the folder as it was. The figures
    ``pivotctl plot`` drew there show the results replaced: they are removed."""
    from pivotctl.folders import atomic_writes
    from pivotctl.plots import error_vs_target, errors_by_part

    def table(path: Path) -> None:
        with path.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(report["cells"][0]))
            writer.writeheader()
            writer.writerows(report["cells"])

    name = report["policy"] if report["policy"] == SCRIPTED else Path(report["policy"]).parent.name
    results, csv_file, figure = (out / file for file in result_files())
    try:
        atomic_writes({results: lambda tmp: tmp.write_text(jsonout.dumps(report, indent=2)), csv_file: table,
                       figure: lambda tmp: error_vs_target(errors_by_part(report), tmp, f"{name}: final error per part")})
        for stale in out.glob(PLOT_FIGURES):
            if is_plot_figure(stale):  # plot's own figures of the results replaced; a file of that name of another's stays
                stale.unlink()
    except OSError as exc:
        fail(f"cannot write to {out}: {exc.strerror or exc}")


def _print_sweep(report: dict) -> None:
    """The cells as a table that fits 80 columns, then success overall, per backend and per part."""
    from rich.table import Table

    say(f"{report['policy']}, {report['runs']} run{'' if report['runs'] == 1 else 's'} per cell:")
    table = Table("backend", "part", "target", "success", "drops", "error", "std", "steps",
                  caption="angles in deg; steps: mean of the successful runs")
    for c in report["cells"]:
        steps = "-" if c["steps_to_success"] is None else f"{c['steps_to_success']:.0f}"
        std = "-" if c["runs"] < 2 else f"{c['error_std']:.2f}"
        table.add_row(c["backend"], c["part"], f"{c['target']:+.1f}", f"{c['success_rate']:.0%}",
                      f"{c['drop_rate']:.0%}", f"{c['error_mean']:+.2f}", std, steps)
    console().print(table)
    s = report["summary"]
    lines = [f"success {s['success_rate']:.1%}: " + ", ".join(f"{b} {v:.1%}" for b, v in s["per_backend"].items()),
             "per part: " + ", ".join(f"{p} {v:.1%}" for p, v in s["per_part"].items())]
    if "gap_pp" in s:
        lines.append(f"cross-simulator gap: {s['gap_pp']:.1f} pp overall, {s['cell_gap_pp']:.1f} pp per cell")
    for line in lines:
        say(line)
