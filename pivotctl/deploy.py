"""The deploy loop: a trained policy pivots a part on a robot, through the driver interface.

Every driver cycle the loop sends one setpoint from the smoother and waits for the next cycle.
Every control step (a whole number of cycles) it first reads the measured joints from the driver
and the part from its sensor, builds the observation the policy was trained on, and gives the
policy's action to the smoother as its new target. The success rules are the env's: the hold
counts control steps in the zone, and the run ends once it reaches the hold time.

It ends on success, timeout, a dropped part, a fault or Ctrl-C. A fault is any exception inside the
loop (the driver's protective stop, a reading that is not finite, a policy that raises or returns
NaN, a smoother failure); the report names where it arose and its type, in one line. In every case
the setpoints brake to a stand-still within the limits, where the robot can still follow them, and
the driver is stopped. The smoother brakes; if it fails while braking, or if its state has moved past
the last setpoint the driver took, a jerk-limited brake of the loop's own (no ruckig) continues from
the setpoints sent. The brake takes at most :data:`BRAKE_TIME`; while it runs (in the main thread),
SIGINT and SIGTERM are only recorded, so a second Ctrl-C cannot cut it short. During the loop the
first of them ends the run as Ctrl-C does.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType, TracebackType

import numpy as np

from pivotctl import rules
from pivotctl.backends.base import State
from pivotctl.policy import LearnedPolicy, PolicyError
from pivotctl.recording import Pose, RolloutTrace
from pivotctl.robots.cell import CellJoints
from pivotctl.robots.driver import Driver
from pivotctl.robots.limits import JOINTS, RobotLimits, cell_limits, cycles_in_step, egm_limits, load_limits
from pivotctl.robots.mock import MockDriver, held_plant
from pivotctl.robots.sensor import MockPartSensor, PartSensor
from pivotctl.robots.smoother import REST_VELOCITY, Smoother
from pivotctl.scene import Part, Scene, scene_from_dict

Policy = Callable[[np.ndarray], np.ndarray]
"""Maps an observation to an action in [-1, 1]^2."""
BRAKE_TIME = 2.0
"""Longest the setpoints may take to come to rest at the end, s."""
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""The signals that end a run, and that the brake defers."""


class ReadingError(ValueError):
    """A driver or sensor reading, or the observation built from them, that the policy must not see."""


def describe(exc: BaseException) -> str:
    """An exception as one line: its type and its message with the line breaks folded."""
    message = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {message}" if message else type(exc).__name__


class _StopSignals:
    """SIGINT and SIGTERM during a run: while ``armed`` the first ends the loop as Ctrl-C; the rest are only recorded.

    Python runs signal handlers in the main thread only; elsewhere the run keeps the process's handlers
    (and a stop signal reaches the main thread, not the loop). Signals the process ignores stay ignored.
    """

    def __init__(self) -> None:
        self.armed = False
        """Whether a stop signal raises KeyboardInterrupt (only while the control steps run)."""
        self.deferred: list[str] = []
        """The signals that arrived unarmed."""
        self._previous: dict[int, object] = {}

    def __enter__(self) -> _StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                if signal.getsignal(sig) is not signal.SIG_IGN:
                    self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)  # None: set outside Python

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.armed:
            self.armed = False  # one KeyboardInterrupt: a second signal while it unwinds is deferred
            raise KeyboardInterrupt
        self.deferred.append(signal.Signals(signum).name)


@dataclass
class DeployReport:
    """What a deploy run did."""

    outcome: str
    """success, timeout, dropped, fault or interrupted."""
    target: float
    final_error: float | None
    """theta_part - theta_tgt at the end (at success: when the hold completed), deg."""
    time_to_success: float | None
    """Seconds from the first setpoint until the hold completed."""
    control_steps: int
    cycles: int
    setpoints: dict[str, dict[str, float]]
    """Per joint: the largest velocity, acceleration and jerk of the streamed setpoints (finite
    differences at the driver's cycle) and the limits."""
    timing: dict[str, float]
    """Compute time per cycle (median, p99, max, microseconds), of which the smoother's; cycles over budget."""
    faults: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class MockSetup:
    """How the mock robot and its part sensor behave."""

    plant: str = "mujoco"
    """The backend that simulates the robot and the part."""
    realtime: bool = False
    latency: int = 0
    """Cycles from a setpoint's arrival to its effect."""
    joint_noise: float = 0.0
    """Standard deviation of the measured joint R angle, deg."""
    sensor_noise: float = 0.0
    """Standard deviation of the part sensor's angle, deg."""
    sensor_delay: int = 0
    """Cycles by which the part sensor lags."""
    watchdog: int = 50
    """Cycles without a setpoint before the controller stops the robot."""
    seed: int = 0
    """Seeds the initial perturbation (as the env's reset with this seed) and the noise."""


def mock_robot(scene: Scene, part: str, limits: RobotLimits, setup: MockSetup,
               init_noise: float = 0.5) -> tuple[MockDriver, MockPartSensor, CellJoints]:
    """A mock robot holding ``part``, perturbed at start as the env's reset with the same seed perturbs it."""
    plant = held_plant(setup.plant, scene, part, setup.seed, init_noise)
    joints = CellJoints(scene, part)
    robot = MockDriver(plant, limits, joints, latency=setup.latency, noise=math.radians(setup.joint_noise),
                       realtime=setup.realtime, watchdog=setup.watchdog, seed=setup.seed)
    sensor = MockPartSensor(robot, noise=setup.sensor_noise, delay=setup.sensor_delay, seed=setup.seed + 1)
    return robot, sensor, joints


def mock_deploy(policy: LearnedPolicy, part: str, setup: MockSetup, robot: Path | None = None, smoothing: bool = True,
                trace: RolloutTrace | None = None) -> tuple[DeployLoop, MockDriver]:
    """``policy`` in closed loop on a mock robot holding ``part``, set up as ``pivotctl deploy --driver mock``
    sets it up: the policy's cell and start perturbation, and the ruckig smoother (or, without
    ``smoothing``, none) with the limits of ``robot``, else those the policy was trained with, else the
    built-in ones. The caller closes the driver after the run."""
    spec = policy.spec
    cell = scene_from_dict(spec.scene)
    limits = load_limits(robot, cell) if robot or spec.smoothing is None else cell_limits(cell, spec.smoothing)
    arm, sensor, joints = mock_robot(cell, part, limits, setup, init_noise=spec.init_noise)
    loop = DeployLoop(policy.act, spec.observation, cell, arm, sensor, joints, Smoother(limits) if smoothing else None,
                      trace=trace, part_pose=arm.plant.part_pose, part=cell.part(part))
    return loop, arm


def egm_deploy(policy: LearnedPolicy, part: str, robot: Path | None = None, smoothing: bool = True,
               trace: RolloutTrace | None = None) -> tuple[DeployLoop, Callable[[], None]]:
    """``policy`` in closed loop on an ABB cell (EGM, Modbus TCP gripper, UDP part angle) at the connections
    of the robot file ``robot`` (default: those of ``pivotctl emulate egm``), as ``pivotctl deploy --driver
    egm`` sets it up: the limits of ``robot``, else those the policy was trained with, at EGM's 250 Hz unless
    the file sets the period. The sockets are bound here (:class:`~pivotctl.robots.driver.DriverFault` if one
    cannot be); the cell connects when the loop runs. Returns the loop and what closes the sockets."""
    from pivotctl.robots.abb_cell import open_abb_cell
    from pivotctl.robots.connections import check_timing, load_connections

    spec = policy.spec
    cell = scene_from_dict(spec.scene)
    limits = egm_limits(robot, cell, None if robot else spec.smoothing)
    connections = load_connections(robot)
    check_timing(connections, limits.period, str(robot) if robot else "the robot file")
    driver, sensor = open_abb_cell(connections, limits)

    def close() -> None:
        driver.close()
        sensor.close()

    loop = DeployLoop(policy.act, spec.observation, cell, driver, sensor, CellJoints(cell, part),
                      Smoother(limits) if smoothing else None, trace=trace, part=cell.part(part))
    return loop, close


class DeployLoop:
    """Drive ``driver`` with ``policy`` until the part reaches ``target`` or something ends the run.

    :param policy: the trained policy (obs -> action).
    :param observation: the observation mode the policy was trained with.
    :param scene: the cell the policy was trained on (joint ranges, control step, hold time).
    :param driver: a connected-to-be position-streaming robot.
    :param sensor: where the part is in the gripper.
    :param joints: conversions between the task's units and the driver's joint vector.
    :param smoother: shapes the setpoints; None streams the policy's setpoints as they are (a real
        controller refuses them).
    :param trace: records each control step, with the arm angle commanded (the policy's target),
        smoothed (the setpoint streamed) and measured; ``part_pose`` gives the part's pose for its 3D view.
    :param part: the part held, as the operator declares it: a policy with the ``part`` observation
        sees its mass and size.
    """

    def __init__(self, policy: Policy, observation: rules.ObservationMode, scene: Scene, driver: Driver,
                 sensor: PartSensor, joints: CellJoints, smoother: Smoother | None, trace: RolloutTrace | None = None,
                 part_pose: Callable[[], Pose] | None = None, part: Part | None = None) -> None:
        self.policy, self.observation, self.scene, self.part = policy, observation, scene, part
        self.trace, self.part_pose = trace, part_pose
        self.driver, self.sensor, self.joints, self.smoother = driver, sensor, joints, smoother
        self.limits: RobotLimits = driver.limits
        self._setpoint = np.zeros(len(JOINTS))
        self._target = np.zeros(len(JOINTS))
        self._command = (0.0, 1.0)
        """The action last given to the smoother (the ``command`` observation's last two values)."""
        self._error_integral = 0.0
        """The observed error summed over the control steps (the ``integral`` observation's last value)."""
        self.sent: list[np.ndarray] = []
        """The setpoints streamed, after the held one the stream started from."""
        self.compute_times: list[float] = []
        """Per cycle, seconds from the cycle's start to its setpoint's write."""
        self.smoother_times: list[float] = []
        """Per cycle, seconds the smoother took."""
        self._steps, self._error = 0, None
        self._where = "driver"
        """What the loop is calling: where a fault arose."""
        self._brake_notes: list[str] = []

    def run(self, target: float, duration: float) -> DeployReport:
        """Pivot to ``target`` (deg) within ``duration`` seconds; whatever fails inside is a fault in the report."""
        self.sent, self._steps, self._error, self._where, self._brake_notes = [], 0, None, "driver", []
        faults: list[str] = []
        with _StopSignals() as signals:
            try:
                try:
                    signals.armed = True
                    outcome = self._control(target, duration)
                finally:  # a signal before this disarms is a KeyboardInterrupt still caught below; none after it is
                    signals.armed = False
            except KeyboardInterrupt:
                outcome = "interrupted"
            except Exception as exc:  # any failure: the robot must still brake and stop
                outcome, faults = "fault", [f"{self._where}: {describe(exc)}"]
            faults += self._brake_and_stop(faults)
        notes = self._notes() + self._brake_notes
        if signals.deferred:
            notes.append(f"{', '.join(signals.deferred)} deferred: the robot braked and stopped first")
        if self.trace is not None:
            try:
                self.trace.close()
            except Exception as exc:  # the robot has stopped; a recording that cannot be written is one more fault
                faults.append(f"recording: {describe(exc)}")
        return DeployReport(
            outcome=outcome, target=target, final_error=self._error,
            time_to_success=self._steps * self.scene.sim.control_dt if outcome == "success" else None,
            control_steps=self._steps, cycles=max(len(self.sent) - 1, 0), setpoints=self._setpoint_stats(),
            timing=self._timing(), faults=faults, notes=notes)

    def _control(self, target: float, duration: float) -> str:
        """Connect, then run control steps until the run ends; the outcome (success, timeout or dropped)."""
        scene, task = self.scene, self.scene.task
        self._where = "driver"
        start = self.driver.connect()
        if not np.isfinite(start.commanded).all():
            raise ReadingError(f"the held setpoint {start.commanded.tolist()} is not finite")
        self.sent = [start.commanded.copy()]
        if self.smoother is not None:
            self._where = "smoother"
            self.smoother.reset(start.commanded)  # seeded from the held setpoint once; then it follows itself
        self._setpoint = start.commanded.copy()
        self._target = start.commanded.copy()
        arm, grip = self.joints.to_command(start.commanded)
        self._command = (arm / self.scene.arm.joint_limit_deg, 2.0 * grip - 1.0)  # the held setpoint, as an action
        hold, self._error_integral = 0, 0.0
        for step in range(math.ceil(duration / scene.sim.control_dt) + 1):
            state = self._observe()
            self._record(step, state, target)
            self._error = error = rules.angle_error(state.part_angle, target)
            if step > 0:
                hold = rules.next_hold(hold, error, target) if state.held else 0
            if not state.held:
                return "dropped"
            if rules.succeeded(hold, task.hold_steps):
                return "success"
            if step * scene.sim.control_dt >= duration:
                break
            self._error_integral = rules.integrate_error(self._error_integral, error, scene.sim.control_dt)
            self._act(rules.observation(state, target, self.observation, self.part, command=self._command,
                                        error_integral=self._error_integral))
            for _ in range(cycles_in_step(step, self.limits.period, scene.sim.control_dt)):
                self._cycle()
            self._steps = step + 1
        return "timeout"

    def _observe(self) -> State:
        """The state record the policy's observation is built from: joints from the driver, the part from its sensor."""
        self._where = "driver"
        joints = self.driver.read()
        if not (np.isfinite(joints.position).all() and np.isfinite(joints.velocity).all()):
            raise ReadingError(f"the joint reading {joints.position.tolist()} moving at {joints.velocity.tolist()} "
                               "per s is not finite")
        self._where = "part sensor"
        part = self.sensor.read()
        if not (math.isfinite(part.angle) and math.isfinite(part.velocity)):
            raise ReadingError(f"the part reading {part.angle} deg at {part.velocity} deg/s is not finite")
        return State(time=joints.time, arm_angle=math.degrees(joints.position[0]),
                     arm_velocity=math.degrees(joints.velocity[0]), finger_opening=self.joints.opening(joints.position[1]),
                     part_angle=part.angle, part_velocity=part.velocity, held=part.held)

    def _record(self, step: int, state: State, target: float) -> None:
        if self.trace is None:
            return
        self._where = "recording"
        pose = self.part_pose() if self.part_pose else ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        arm = {"arm_commanded": math.degrees(self._target[0]), "arm_smoothed": math.degrees(self._setpoint[0]),
               "arm_measured": state.arm_angle}
        self.trace.add(step, state, target, pose, arm=arm)

    def _act(self, obs: np.ndarray) -> None:
        self._where = "observation"
        if not np.isfinite(obs).all():
            raise ReadingError(f"the observation {obs.tolist()} is not finite")
        self._where = "policy"
        action = np.asarray(self.policy(obs), dtype=float)
        if action.shape != (2,) or not np.isfinite(action).all():
            raise PolicyError(f"the policy returned {action.tolist()}, not two finite numbers; the robot holds")
        arm, grip = np.clip(action, -1.0, 1.0)
        self._command = (float(arm), float(grip))
        target = self.joints.from_command(arm * self.scene.arm.joint_limit_deg, (grip + 1.0) / 2.0)
        self._target = target
        if self.smoother is None:
            self._setpoint = target
        else:
            self._where = "smoother"
            self.smoother.set_target(target)

    def _cycle(self) -> None:
        """Send this cycle's setpoint and wait for the next cycle."""
        begin = time.perf_counter()
        if self.smoother is not None:
            self._where = "smoother"
            self._setpoint = self.smoother.update()
            self.smoother_times.append(time.perf_counter() - begin)
        self._where = "driver"
        self.driver.write(self._setpoint)
        self.compute_times.append(time.perf_counter() - begin)
        self.sent.append(self._setpoint)
        self.driver.wait()

    def _brake_and_stop(self, known: list[str]) -> list[str]:
        """Bring the setpoints to rest within the limits in at most :data:`BRAKE_TIME`, and stop the driver.

        The faults met on the way, less those in ``known`` (a protective stop refuses the brake's setpoints
        with the reason it already gave). Without a smoother nothing brakes: the steps were the policy's own.
        """
        faults, cycles = [], round(BRAKE_TIME / self.limits.period)
        try:
            if self.smoother is not None and self.sent and not self._brake(self.smoother, cycles):
                faults.append(f"brake: not at rest after {BRAKE_TIME:g} s; the driver's stop holds the robot")
        except Exception as exc:  # the driver failed while braking: all that is left is to stop it
            reason = f"{self._where}: {describe(exc)}"
            faults += [] if reason in known else [f"brake: {reason}"]
        try:
            self.driver.stop()
        except Exception as exc:  # reported, not raised: the caller gets its report either way
            faults.append(f"stop: driver: {describe(exc)}")
        return faults

    def _brake(self, smoother: Smoother, cycles: int) -> bool:
        """Stream at most ``cycles`` setpoints to a stand-still; whether they reached it.

        The smoother brakes if its state is the last setpoint sent (after a write that failed it is one cycle
        ahead); if it is not, or if it fails while braking, :func:`_jerk_limited_stop` brakes from the setpoints sent.
        """
        if np.array_equal(smoother.position, self.sent[-1]):
            smoother.hold()
            while cycles > 0 and not smoother.at_rest:
                self._where = "smoother"
                try:
                    setpoint = smoother.update()
                except Exception as exc:  # ruckig may fail on any limits; the fallback needs none of it
                    self._brake_notes.append(f"the smoother failed while braking ({describe(exc)}); "
                                             "the fallback brake took over")
                    break
                self._send(setpoint)
                cycles -= 1
            else:  # no failure: the smoother's brake is the whole brake
                return smoother.at_rest
        else:
            self._brake_notes.append("the smoother had moved past the last setpoint sent; the fallback brake took over")
        setpoints, at_rest = _jerk_limited_stop(self.sent[-3:], self.limits, cycles)
        for setpoint in setpoints:
            self._send(setpoint)
        return at_rest

    def _send(self, setpoint: np.ndarray) -> None:
        """One braking cycle: send ``setpoint`` and wait for the next cycle."""
        self._where = "driver"
        self.driver.write(setpoint)
        self.sent.append(setpoint)
        self.driver.wait()

    def _setpoint_stats(self) -> dict[str, dict[str, float]]:
        sent, dt = np.array(self.sent).reshape(-1, len(JOINTS)), self.limits.period  # none sent if connect failed
        stats = {}
        for i, name in enumerate(JOINTS):
            limits = self.limits.joints[name]
            stats[name] = {
                "max_velocity": _peak(np.diff(sent[:, i]) / dt), "limit_velocity": limits.max_velocity,
                "max_acceleration": _peak(np.diff(sent[:, i], 2) / dt**2), "limit_acceleration": limits.max_acceleration,
                "max_jerk": _peak(np.diff(sent[:, i], 3) / dt**3), "limit_jerk": limits.max_jerk,
            }
        return stats

    def _timing(self) -> dict[str, float]:
        compute = np.array(self.compute_times) * 1e6
        smoothing = np.array(self.smoother_times) * 1e6
        period_us = self.limits.period * 1e6

        def percentiles(values: np.ndarray, prefix: str) -> dict[str, float]:
            if not len(values):
                return {}
            return {f"{prefix}median_us": float(np.median(values)), f"{prefix}p99_us": float(np.percentile(values, 99)),
                    f"{prefix}max_us": float(values.max())}

        overruns = int((compute > period_us).sum())
        return {"period_us": period_us, **percentiles(compute, ""), **percentiles(smoothing, "smoother_"),
                "overruns": overruns, "overrun_share": overruns / max(len(compute), 1),
                "late_cycles": getattr(self.driver, "late_cycles", 0),
                "skipped_messages": getattr(self.driver, "skipped_messages", 0)}

    def _notes(self) -> list[str]:
        if self.smoother is None:
            return ["no smoothing: the policy's setpoints were streamed as they are"]
        notes = []
        if self.smoother.clamped:
            notes.append(f"{self.smoother.clamped} targets clamped into the joint limits less the margin")
        if self.smoother.rejected:
            notes.append(f"{self.smoother.rejected} non-finite targets rejected")
        return notes


def _peak(values: np.ndarray) -> float:
    return float(np.abs(values).max()) if len(values) else 0.0


def _jerk_limited_stop(recent: list[np.ndarray], limits: RobotLimits, cycles: int) -> tuple[list[np.ndarray], bool]:
    """At most ``cycles`` setpoints that bring the stream ending in ``recent`` to rest, and whether they reach it.

    The brake without ruckig, for when it failed: it works on the finite differences by which the
    controller (and the report) measure a stream, so it continues from what was sent. Each cycle every
    joint takes the acceleration from which a ramp back to zero at the jerk limit ends at zero velocity,
    or the nearest one that the jerk and acceleration limits allow from the last cycle's. Pure arithmetic
    on finite numbers: it cannot fail. Setpoints stay within the joint range, the one place a limit may
    give way (a controller refuses a setpoint beyond it).
    """
    dt = limits.period
    step = limits.array("max_jerk") * dt  # the most the acceleration may change in one cycle
    top = limits.array("max_acceleration")
    lower, upper = limits.array("lower"), limits.array("upper")
    before, last, position = ([recent[0]] * 2 + list(recent))[-3:]
    velocity = (position - last) / dt
    acceleration = (velocity - (last - before) / dt) / dt

    def at_rest() -> bool:
        return bool(np.abs(velocity).max() < REST_VELOCITY and np.abs(acceleration).max() < REST_VELOCITY / dt)

    setpoints = []
    while len(setpoints) < cycles and not at_rest():
        # In units of step * dt, the velocity shed by u steps of acceleration (n <= u < n + 1) and the ramp from there
        # back to zero at the jerk limit is u (n + 1) - n (n + 1) / 2; the acceleration wanted sheds all that is left.
        left = np.abs(velocity) / (step * dt)
        n = np.floor((np.sqrt(8 * left + 1) - 1) / 2)
        wanted = -np.sign(velocity) * step * (left + n * (n + 1) / 2) / (n + 1)
        chosen = np.clip(wanted, np.maximum(acceleration - step, -top), np.minimum(acceleration + step, top))
        following = np.clip(position + (velocity + chosen * dt) * dt, lower, upper)
        moved = (following - position) / dt
        velocity, acceleration, position = moved, (moved - velocity) / dt, following
        setpoints.append(position)
    return setpoints, at_rest()
