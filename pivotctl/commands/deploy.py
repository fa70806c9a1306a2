"""``pivotctl deploy``: a policy in closed loop through a position-streaming robot driver."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from pivotctl import caps, jsonout
from pivotctl.commands.common import (
    JsonOption,
    RecordOption,
    bad_input,
    check_backend,
    check_choice,
    check_named,
    check_range,
    check_rrd,
    check_seed,
    console,
    fail,
    say,
    warn_contract,
)
from pivotctl.robots import DRIVERS
from pivotctl.specs import SMOOTHINGS, Overrides

if TYPE_CHECKING:
    from collections.abc import Callable

    from pivotctl.deploy import DeployLoop, DeployReport
    from pivotctl.policy import LearnedPolicy, PolicyFiles
    from pivotctl.recording import RolloutTrace
    from pivotctl.robots.mock_setup import MockSetup
    from pivotctl.runs import EnvSpec
    from pivotctl.scene import Scene


def deploy(
    policy: Annotated[Path, typer.Argument(metavar="POLICY", help="Run folder, policy .zip or exported folder.")],
    target: Annotated[float, typer.Option(help="Target angle of the part relative to the gripper, deg.")] = 30.0,
    driver: Annotated[str, typer.Option(help=f"Robot driver: {', '.join(DRIVERS)}.")] = "mock",
    duration: Annotated[float | None, typer.Option(help="Give up after this many seconds (default: the episode "
                                                         "length the policy was trained with).")] = None,
    part: Annotated[str | None, typer.Option(help="Catalog part held (default: the policy's).")] = None,
    smoothing: Annotated[str, typer.Option(help=f"{' or '.join(SMOOTHINGS)}: none streams the policy's setpoints "
                                                "unshaped (a real controller refuses them).")] = "ruckig",
    robot: Annotated[Path | None, typer.Option("--robot", help="TOML robot file: limits (default: those the policy "
                                                                "was trained with, else the built-in ones) and, "
                                                                "for egm, the connections.")] = None,
    plant: Annotated[str, typer.Option(help="Mock: the backend that simulates the robot and part "
                                            "({backends}).")] = "mujoco",
    realtime: Annotated[bool, typer.Option(help="Mock: run on the wall clock instead of in lock-step.")] = False,
    latency: Annotated[int, typer.Option(help="Mock: cycles from a setpoint to its effect.")] = 0,
    joint_noise: Annotated[float, typer.Option(help="Mock: noise of the measured arm angle (std, deg).")] = 0.0,
    sensor_noise: Annotated[float, typer.Option(help="Mock: noise of the part sensor (std, deg).")] = 0.0,
    sensor_delay: Annotated[int, typer.Option(help="Mock: cycles by which the part sensor lags.")] = 0,
    watchdog: Annotated[int, typer.Option(help="Mock: cycles without a setpoint before a protective stop.")] = 50,
    seed: Annotated[int, typer.Option(help="Mock: seed of the start perturbation and the noise.")] = 0,
    ignore_contract: Annotated[bool, typer.Option(help="Go on when the run file's env does not match the policy's "
                                                       "contract.")] = False,
    record: RecordOption = None,
    as_json: JsonOption = False,
) -> None:
    """Pivot a part on a robot, the policy in closed loop (mock or EGM).

    The driver streams positions: each control step the policy sees the measured joints and the
    part sensor; ruckig turns its actions into one limited setpoint per driver cycle. --driver mock simulates the robot in this
    process; --driver egm streams to an ABB controller over EGM at 250 Hz, the gripper over Modbus
    TCP and the part angle over UDP, at the robot file's addresses (default: those of "pivotctl
    emulate egm", running in another terminal). Ends on success (exit 0), timeout, a dropped
    part or a fault (exit 1: a protective stop, a reading that is not finite, a policy or smoother
    that fails, a policy with no action within half the robot's silence (the stream goes on
    toward its last target meanwhile), a loop that ran late past the robot's silence; the reason in
    one line), or Ctrl-C, SIGTERM, SIGHUP or SIGQUIT (exit 130, even
    while a policy hangs). In every case the robot brakes to rest within its limits and the driver stops (a
    controller that has itself stopped, or that the loop left silent past its silence, takes no
    brake: it holds the robot); the brake takes at most 2 s and ignores further Ctrl-C. A policy
    whose contract claims looser limits than the robot's is refused.
    A run file whose env no longer matches the policy's contract (observation, actuator, control
    step) is refused unless --ignore-contract is given. The robot file's keys are in
    examples/robot.toml and examples/robot-egm.toml; a real ABB cell: docs/howto/abb.md.

    Examples:

    \b
        pivotctl deploy examples/policy-deploy/export --target 30
        pivotctl deploy examples/policy-deploy --target -20 --part 3 --realtime
        pivotctl deploy examples/policy-deploy --latency 2 --sensor-delay 5 --json
        pivotctl deploy examples/policy-deploy --target 25 --record deploy.rrd
        pivotctl deploy examples/policy-deploy --plant pybullet --sensor-noise 0.2
        pivotctl deploy examples/policy-deploy --robot examples/robot-egm.toml
        pivotctl deploy examples/policy-deploy/export --driver egm --target 30
    """
    check_choice("driver", driver, DRIVERS)
    check_choice("smoothing", smoothing, SMOOTHINGS)
    check_backend(plant, "plant")
    check_named("--part", part)
    if duration is not None and not 0 < duration <= caps.DURATION_MAX_S:
        fail(f"--duration must be positive and at most {caps.DURATION_MAX_S:g} s, got {duration}")
    from pivotctl.robots.connections import load_connections  # the robot side, once its choices are checked
    from pivotctl.robots.mock_setup import MockSetup

    setup = MockSetup(plant=plant, realtime=realtime, latency=latency, joint_noise=joint_noise,
                      sensor_noise=sensor_noise, sensor_delay=sensor_delay, watchdog=watchdog, seed=seed)
    _check_mock(setup, driver)
    with bad_input():
        found, cell, part = _load(policy, target, part, ignore_contract)
        spec = found.spec
        _check_robot(robot, driver, spec)
        check_rrd(record)
        from pivotctl.deploy import describe  # the policy's runtime, ruckig and rerun: once the options are checked
        from pivotctl.policy import open_policy
        from pivotctl.recording import Recording, RecordingError

        learned = open_policy(found)
        recording = Recording(record, "deploy") if record else None
        try:
            loop, close = _open(driver, learned, part, setup, robot, smoothing == "ruckig",
                                recording.trace("deploy", cell, part) if recording else None)
        except BaseException:
            if recording:
                recording.close()
            raise
    unwritten = None  # why the recording could not be written (the arm at rest by then, no partial file left)
    try:
        try:
            report = loop.run(target, duration or cell.task.max_steps * cell.sim.control_dt, one_core=True)
        finally:
            close()
            if recording:
                try:
                    recording.close()
                except RecordingError as exc:
                    unwritten = str(exc)
    except Exception as exc:  # the loop reports its own faults; anything else is one line too, never a traceback
        typer.echo(f"pivotctl: fault: {describe(exc)}", err=True)
        raise typer.Exit(1) from None
    if spec.smoothing is None and smoothing == "ruckig":
        report.notes.append("the policy was trained without setpoint smoothing")
    if record and unwritten is None:
        report.notes.append(f"recorded to {record} (open it with: rerun {record})")
    if as_json:
        where = {"plant": plant} if driver == "mock" else load_connections(robot).addresses()
        typer.echo(jsonout.dumps({"policy": str(learned.path), "part": part, "driver": driver} | where
                                 | report.as_dict()
                                 | ({"recording": str(record), "recording_error": unwritten} if record else {})))
    else:
        _print_deploy(report)
    faults = f"fault: {'; then '.join(report.faults)}" if report.faults else None  # the first, then any while braking
    if unwritten is not None:  # a file that could not be written is exit 2, the run's own end said with it
        typer.echo(f"pivotctl: error: {unwritten}; the run ended {report.outcome}{f' ({faults})' if faults else ''}",
                   err=True)
        _exit(report.outcome, loop, code=2)
    if faults:
        typer.echo(f"pivotctl: {faults}", err=True)
    _exit(report.outcome, loop)


EXIT_GRACE = 0.2
"""Seconds deploy waits at exit for a policy call that missed its deadline to return (onnxruntime stops a
cancelled run within milliseconds)."""


def _exit(outcome: str, loop: DeployLoop, code: int | None = None) -> None:
    """End with ``code``, by default the outcome's: 0 on success, 130 interrupted, else 1. While a policy call
    past its deadline still runs in its worker thread after :data:`EXIT_GRACE`, the process exits at once (its
    report written), not in the interpreter's teardown, which would free the runtime under the call."""
    if code is None:
        code = 130 if outcome == "interrupted" else 0 if outcome == "success" else 1
    if not loop.policy_settles(EXIT_GRACE):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    if code:
        raise typer.Exit(code)


def _load(policy: Path, target: float, part: str | None, ignore_contract: bool) -> tuple[PolicyFiles, Scene, str]:
    """The policy's files (read as data), its cell and the part held, refused in one line unless the policy can
    pivot it to ``target``."""
    from pivotctl.policy import check_contract, read_policy
    from pivotctl.specs import check_target, resolve_spec

    found = read_policy(policy)
    warn_contract(check_contract(found, found.spec, go_on=ignore_contract))
    if found.spec.actuator != "position":
        fail(f"{found.path} commands joint torques; a position-streaming robot takes position setpoints")
    spec = resolve_spec(found.spec, Overrides(part=part))
    check_target(spec, target)
    return found, spec.scene, spec.part


def _check_robot(robot: Path | None, driver: str, spec: EnvSpec) -> None:
    """The robot file, read as the driver will read it (its limits against the policy's contract; for egm, its
    connections and their timing), before the policy and the simulators load."""
    from pivotctl.robots.connections import check_timing, load_connections
    from pivotctl.robots.limits import policy_limits

    limits = policy_limits(robot, spec.scene, spec.smoothing, egm=driver == "egm")
    if driver == "egm":
        check_timing(load_connections(robot), limits.period, str(robot) if robot else "the robot file")


def _open(driver: str, learned: LearnedPolicy, part: str, setup: MockSetup, robot: Path | None, smoothing: bool,
          trace: RolloutTrace | None) -> tuple[DeployLoop, Callable[[], None]]:
    """The deploy loop on ``driver``, and what closes the driver; a port that cannot be bound is one line, exit 1."""
    from pivotctl.deploy import describe, egm_deploy, mock_deploy
    from pivotctl.robots.driver import DriverFault

    try:
        if driver == "egm":
            return egm_deploy(learned, part, robot, smoothing, trace)
        loop, arm = mock_deploy(learned, part, setup, robot, smoothing, trace)
        return loop, arm.close
    except DriverFault as exc:
        typer.echo(f"pivotctl: fault: {describe(exc)}", err=True)
        raise typer.Exit(1) from None


def _check_mock(setup: MockSetup, driver: str) -> None:
    """The mock robot's options, within the caps of :mod:`pivotctl.caps`, and given to the mock only."""
    from pivotctl.robots.mock_setup import HISTORY, MockSetup

    if driver != "mock":
        default = MockSetup()
        for name in ("plant", "realtime", "latency", "joint_noise", "sensor_noise", "sensor_delay", "watchdog",
                     "seed"):
            if getattr(setup, name) != getattr(default, name):
                fail(f"--{name.replace('_', '-')} is an option of the mock driver; {driver} is a real robot's "
                     "(pivotctl emulate egm takes the plant's options)")

    for name, value in (("--latency", setup.latency), ("--sensor-delay", setup.sensor_delay),
                        ("--joint-noise", setup.joint_noise), ("--sensor-noise", setup.sensor_noise)):
        if not value >= 0:
            fail(f"{name} must be zero or positive, got {value}")
    if setup.watchdog < 1:
        fail(f"--watchdog must be at least 1 cycle, got {setup.watchdog}")
    if setup.sensor_delay >= HISTORY:
        fail(f"--sensor-delay must be below {HISTORY} cycles")
    check_range("--latency", setup.latency, 0, caps.LATENCY_CYCLES_MAX)
    check_range("--watchdog", setup.watchdog, 1, caps.WATCHDOG_CYCLES_MAX)
    check_range("--joint-noise", setup.joint_noise, 0.0, caps.NOISE_DEG_MAX)
    check_range("--sensor-noise", setup.sensor_noise, 0.0, caps.NOISE_DEG_MAX)
    check_seed(setup.seed)


def _print_deploy(report: DeployReport) -> None:
    from rich.table import Table

    from pivotctl.robots.limits import UNITS

    error = "-" if report.final_error is None else f"{report.final_error:+.2f} deg"
    when = "-" if report.time_to_success is None else f"{report.time_to_success:.2f} s"
    say(f"{report.outcome}: target {report.target:+.1f} deg, final error {error}, time to success {when}, "
        f"{report.cycles} cycles")
    if not report.cycles:  # a fault before the first setpoint (nothing to reach, say): no table of zeros
        return
    table = Table("joint", "max velocity", "max acceleration", "max jerk", title="streamed setpoints against the limits")
    for name, s in report.setpoints.items():
        peaks = (f"{s['max_' + k]:.4g} / {s['limit_' + k]:.4g}" for k in ("velocity", "acceleration", "jerk"))
        table.add_row(f"{name} ({UNITS[name]})", *peaks)
    console().print(table)
    t = report.timing
    if "median_us" in t:
        say(f"compute per cycle: median {t['median_us']:.1f} us, p99 {t['p99_us']:.1f} us, max {t['max_us']:.1f} us "
            f"(period {t['period_us']:.0f} us); overruns {t['overruns']}, late cycles {t['late_cycles']}"
            + (f", ignored datagrams {t['ignored_datagrams']}" if t.get("ignored_datagrams") else ""))
    for line in report.notes:
        say(f"note: {line}")
