"""``pivotctl emulate egm``: an ABB cell on this machine, to rehearse ``deploy --driver egm`` over real sockets."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from pivotctl import caps, jsonout
from pivotctl.commands.common import (
    JsonOption,
    SceneOption,
    bad_input,
    check_backend,
    check_named,
    check_range,
    check_seed,
    fail,
)

if TYPE_CHECKING:
    from pivotctl.robots.emulator import RunReport

emulate_app = typer.Typer(help="Play a robot cell here, to rehearse a deploy over real sockets.",
                          no_args_is_help=True, rich_markup_mode=None)


@emulate_app.command()
def egm(
    policy: Annotated[Path | None, typer.Option("--policy", help="Emulate the cell this policy was trained on: its "
                                                                 "scene, part and robot limits, as deploy takes "
                                                                 "them (default: the built-in cell).")] = None,
    plant: Annotated[str, typer.Option(help="The backend that simulates the robot and part "
                                            "({backends}).")] = "mujoco",
    part: Annotated[str | None, typer.Option(help="Catalog part in the gripper (default: the policy's, else "
                                                  "1).")] = None,
    scene: SceneOption = None,
    robot: Annotated[Path | None, typer.Option("--robot", help="TOML robot file: limits, and the [egm], [gripper] "
                                                                "and [part_sensor] ports (default: those deploy "
                                                                "uses without one).")] = None,
    realtime: Annotated[bool, typer.Option(help="Send every 4 ms on the wall clock, as a real controller does "
                                                "(default: lock-step, each cycle as soon as deploy answers).")] = False,
    loss: Annotated[float, typer.Option(help="Share of the datagrams lost each way, 0 to 0.5.")] = 0.0,
    jitter: Annotated[float, typer.Option(help="Delay each controller message by up to this many ms (below the "
                                               "cycle).")] = 0.0,
    runs: Annotated[int, typer.Option(help="Exit after this many runs (0: until Ctrl-C).")] = 0,
    max_time: Annotated[float, typer.Option(help="Exit after this many seconds (0: no limit).")] = 0.0,
    seed: Annotated[int, typer.Option(help="Seed of the first run's start perturbation (then +1 per run) and of "
                                           "the losses.")] = 0,
    as_json: JsonOption = False,
) -> None:
    """Emulate an ABB cell here: EGM robot, Modbus gripper, part sensor.

    One process on 127.0.0.1 plays the robot controller (an EGM client sending EgmRobot messages at
    250 Hz over a simulated plant, which enforces the robot file's limits), a Robotiq-style gripper
    (Modbus TCP server) and the part-angle sensor (UDP). Its defaults are deploy's: run
    "pivotctl deploy POLICY --driver egm" in another terminal. Each run starts with deploy's first
    target and ends when deploy has been silent for 0.5 s; the cell then holds a fresh part for the
    next run. As a real controller does, it ends the EGM session once deploy has sent nothing for
    the robot file's egm.silence_ms: R, if still moving, is stopped there (reported with the velocity
    it stopped from), and a target continuing that stream is refused. A line per run gives its
    cycles, late cycles, round trip, where the part ended and any stop (with --json, one object at
    exit). Give both commands the same --robot file, and --policy the
    policy deploy runs, so that both sides agree on the cell. Ctrl-C or SIGTERM stops it (exit 0),
    with its report; Ctrl-C does so in a script's background job (started with &) too.

    Examples:

    \b
        pivotctl emulate egm
        pivotctl emulate egm --plant pybullet --part 3 --realtime
        pivotctl emulate egm --loss 0.05 --jitter 2 --runs 3 --json
        pivotctl emulate egm --policy examples/policy-deploy/export
        pivotctl emulate egm --robot examples/robot-egm.toml
    """
    import math
    import time

    check_backend(plant, "plant")
    check_named("--part", part)
    if policy is not None and scene is not None:
        fail("--policy brings its own cell; give --scene without it")
    check_range("--loss", loss, 0.0, 0.5)
    check_range("--runs", runs, 0, caps.RUNS_PER_CELL_MAX)
    check_range("--max-time", max_time, 0.0, caps.EMULATE_MAX_S)
    check_seed(seed)
    from pivotctl.robots.connections import load_connections
    from pivotctl.robots.limits import policy_limits
    from pivotctl.specs import Overrides, resolve_spec

    with bad_input():
        found = None
        if policy is not None:
            from pivotctl.policy import open_policy, read_policy

            found = read_policy(policy)
        spec = resolve_spec(None if found is None else found.spec, Overrides(scene=scene, part=part))
        cell_scene, part = spec.scene, spec.part
        connections = load_connections(robot)
        limits = policy_limits(robot, cell_scene, spec.smoothing, egm=True)
        from pivotctl.robots.emulator import EmulatedCell, check_loopback, serve  # EGM's protobuf: once a cell is read

        check_loopback(connections)
        if not 0 <= jitter < limits.period * 1000 or not math.isfinite(jitter):
            fail(f"--jitter must be at least 0 and below the {limits.period * 1000:g} ms cycle, got {jitter}")
        if found is not None:
            open_policy(found)  # the policy deploy will run, whole (its weights or model), once the options are checked

    def report(run: RunReport) -> None:
        typer.echo(_run_line(run), err=as_json)

    cell = EmulatedCell(cell_scene, part, plant, limits, connections, seed=seed, loss=loss, on_run=report)
    begin = time.monotonic()
    addresses = connections.addresses()

    def ready() -> None:
        typer.echo(f"emulating on 127.0.0.1: an EGM controller at {1 / limits.period:g} Hz "
                   f"({'real time' if realtime else 'lock-step'}) sending to {addresses['egm']}, a gripper serving "
                   f"Modbus TCP on {addresses['gripper']}, part {part} ({plant}) streamed to "
                   f"{addresses['part_sensor']}; Ctrl-C stops", err=as_json)

    terminated = threading.Event()
    interrupted = False
    try:
        with _stop_signals(terminated):
            serve(cell, connections, realtime, jitter / 1000, loss, seed, on_ready=ready,
                  should_stop=lambda: terminated.is_set() or (runs and len(cell.runs) >= runs)
                  or (max_time and time.monotonic() - begin > max_time))
        interrupted = terminated.is_set()
    except KeyboardInterrupt:
        interrupted = True
    except Exception as exc:  # a port in use, or the plant failing in the controller's thread: one line
        from pivotctl.deploy import describe
        from pivotctl.robots.driver import DriverFault

        message = " ".join(str(exc).split()) if isinstance(exc, DriverFault) else f"emulator: {describe(exc)}"
        typer.echo(f"pivotctl: error: {message}", err=True)
        raise typer.Exit(1) from None
    if as_json:
        typer.echo(jsonout.dumps({"plant": plant, "part": part, "realtime": realtime, "loss": loss, "jitter_ms": jitter,
                                  "period": limits.period, "interrupted": interrupted,
                                  "runs": [vars(run) for run in cell.runs]}))
    else:
        typer.echo(f"{len(cell.runs)} run(s) served" + ("; interrupted" if interrupted else ""))


@contextlib.contextmanager
def _stop_signals(terminated: threading.Event) -> Iterator[None]:
    """For the duration, SIGTERM sets ``terminated`` (the serve loop then ends as after its runs, and the
    report is printed), and Ctrl-C raises KeyboardInterrupt even where SIGINT came ignored: bash ignores it
    in the jobs a script starts with ``&``, which would leave the emulator deaf to it. A SIGTERM the process
    ignores stays ignored. Only the main thread takes signals; elsewhere this does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {}
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        previous[signal.SIGINT] = signal.signal(signal.SIGINT, signal.default_int_handler)
    if signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN:
        previous[signal.SIGTERM] = signal.signal(signal.SIGTERM, lambda signum, frame: terminated.set())
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)  # None: set outside Python


def _run_line(run: RunReport) -> str:
    trip = run.round_trip_ms
    trip_text = f"round trip median {trip['median']:.2f} ms, p99 {trip['p99']:.2f} ms" if trip else "no round trips"
    where = f"part at {run.part_angle:+.2f} deg, {'held' if run.held else 'dropped'}"
    end = f"; robot stopped from R at {run.end_velocity_deg_s:+.1f} deg/s: {run.stop}" if run.stop else ""
    end += f"; {run.refused} target(s) refused" if run.refused else ""
    went_on = f" (went on with run {run.run - 1}'s cell: its deploy came before the run had ended)" if run.continued else ""
    return f"run {run.run}{went_on}: {run.cycles} cycles, {run.late_cycles} late; {trip_text}; {where}{end}"
