"""The deploy loop: a trained policy pivots a part on a robot, through the driver interface.

Every driver cycle the loop sends one setpoint from the smoother and waits for the next cycle.
Every control step (a whole number of cycles) it first reads the measured joints from the driver
and the part from its sensor, builds the observation the policy was trained on, and gives the
policy's action to the smoother as its new target. The success rules are the env's: the hold
counts control steps in the zone, and the run ends once it reaches the hold time.

It ends on success, timeout, a dropped part, a fault or Ctrl-C. A fault is any exception inside the
loop (the driver's protective stop, a reading that is not finite, a policy that raises, returns NaN
or gives no action within its deadline, a smoother failure, the loop's own stall); the report names
where it arose and its type, in one line. In every case but a stall the setpoints brake to a
stand-still within the limits, where the robot can still follow them, and the driver is stopped.
The smoother brakes; if it fails while braking, or if its state has moved past the last setpoint the
driver took, a jerk-limited brake of the loop's own (no ruckig) continues from the setpoints sent.
The brake takes at most :data:`BRAKE_TIME`; while it runs (in the main thread), the stop signals
(:data:`STOP_SIGNALS`: SIGINT, SIGTERM, SIGHUP, SIGQUIT) are only recorded, so a second Ctrl-C cannot
cut it short. During the loop the first of them ends the run as Ctrl-C does.

The policy runs in a worker thread (:mod:`pivotctl.deadline`) and the loop waits for its action at most
half the robot's silence (:data:`POLICY_DEADLINE_SILENCE`; :data:`LOCKSTEP_DEADLINE` in lock-step). On
the wall clock it waits half a cycle at a time and streams each cycle's setpoint toward the last target
in between, so the robot never holds a setpoint for the policy and a late action takes effect late (the
report counts them). A policy that hangs is a fault, its run is cancelled where the runtime allows it
(onnxruntime), and the loop never waits on it again, so a hung policy can neither hold the stream nor
keep SIGINT and SIGTERM from ending the run. Before every write, while braking too, the loop checks the
wall time since its last write against the driver's :attr:`~pivotctl.robots.driver.Driver.silence`: a
loop that ran later than that (the process stopped, the machine stalled) has been silent long enough
for the controller to stop the robot itself, so it streams no motion after the gap, not even a brake:
it stops the driver and the report says why. ``pivotctl deploy`` keeps the loop and the policy's worker
on the core the loop runs on, on the wall clock (``DeployLoop.run(one_core=True)``): handing an
observation over is then a switch between two threads of one core, not the wake-up of an idle core.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType, TracebackType

import numpy as np

from pivotctl import rules
from pivotctl.backends.base import State
from pivotctl.deadline import DeadlineCall
from pivotctl.interface import PolicyInterface
from pivotctl.policy import LearnedPolicy, PolicyError
from pivotctl.recording import Pose, RolloutTrace
from pivotctl.robots.cell import CellJoints
from pivotctl.robots.driver import Driver
from pivotctl.robots.limits import JOINTS, RobotLimits, cycles_in_step, policy_limits
from pivotctl.robots.mock import MockDriver, held_plant
from pivotctl.robots.mock_setup import MockSetup
from pivotctl.robots.sensor import MockPartSensor, PartSensor
from pivotctl.robots.smoother import REST_VELOCITY, Smoother
from pivotctl.scene import Part, Scene

Policy = Callable[[np.ndarray], np.ndarray]
"""Maps an observation to an action in [-1, 1]^2."""
BRAKE_TIME = 2.0
"""Longest the setpoints may take to come to rest at the end, s."""
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)
"""The signals that end a run, and that the brake defers: Ctrl-C, a kill, a closed terminal or ssh session,
and Ctrl-\\ (whose default, a core dump, would leave the arm to the controller's silence)."""
REST_HOLD = 0.02
"""How long the stream holds the setpoint it came to rest at before the driver is stopped, s: a controller that
lost the brake's last datagram or two (EGM over UDP) still sees the stream end at rest, not moving."""
POLICY_DEADLINE_SILENCE = 0.5
"""The longest wait for the policy's action on a robot that runs on the wall clock, as a share of the
driver's silence: the time scale on which the controller itself gives up on a PC. The stream goes on
toward the last target meanwhile (:data:`ACTION_WAIT_CYCLES`), so a wait costs the robot no setpoint,
only an action that comes late. Tighter bounds, one driver cycle or one control step, fault on a loaded
machine alone: there each call's two thread wake-ups wait behind other processes' time slices, tens of
ms at p99 (BENCHMARKS.md, deploy timing)."""
ACTION_WAIT_CYCLES = 0.5
"""On the wall clock, how long the loop waits for the policy's action before it streams a cycle's setpoint
toward the last target, in driver cycles: the write must still land within its cycle. An action that comes
later takes effect a cycle or more late (counted in the report), as if its control step were longer; the
robot never holds a setpoint for the policy, so a brake after a missed deadline continues a live stream."""
LOCKSTEP_DEADLINE = 1.0
"""The wait for the policy's action, s, on a driver in lock-step with the loop (no silence): the robot waits
for the loop there, so the deadline only has to catch a policy that hangs."""
SWITCH_INTERVAL_CYCLES = 0.25
"""Python's GIL switch interval during a run, in driver cycles: a policy thread that holds the GIL (Python
code; onnxruntime and torch release it) hands it back within a quarter cycle, not Python's default 5 ms."""


class Stall(RuntimeError):
    """The loop fell silent past the robot's silence: the controller has stopped the robot on its own."""


class ReadingError(ValueError):
    """A driver or sensor reading, or the observation built from them, that the policy must not see."""


def describe(exc: BaseException) -> str:
    """An exception as one line: its type and its message with the line breaks folded."""
    message = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {message}" if message else type(exc).__name__


class _StopSignals:
    """The stop signals during a run: while ``armed`` the first ends the loop as Ctrl-C; the rest are only recorded.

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
    """Compute time per cycle (median, p99, max, microseconds), of which the smoother's; the policy's action per
    control step (``act_``, before the step's first cycle); cycles over budget."""
    faults: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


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
    ``smoothing``, none) with the limits of ``robot``, else the built-in ones, tightened where the policy
    was trained tighter (:func:`~pivotctl.robots.limits.policy_limits`: a looser contract is refused). The
    caller closes the driver after the run."""
    spec = policy.spec
    cell = spec.scene
    limits = policy_limits(robot, cell, spec.smoothing)
    arm, sensor, joints = mock_robot(cell, part, limits, setup, init_noise=spec.init_noise)
    loop = DeployLoop(policy.act, spec.observation, cell, arm, sensor, joints, Smoother(limits) if smoothing else None,
                      trace=trace, part_pose=arm.plant.part_pose, part=cell.part(part), cancel=policy.cancel)
    return loop, arm


def egm_deploy(policy: LearnedPolicy, part: str, robot: Path | None = None, smoothing: bool = True,
               trace: RolloutTrace | None = None) -> tuple[DeployLoop, Callable[[], None]]:
    """``policy`` in closed loop on an ABB cell (EGM, Modbus TCP gripper, UDP part angle) at the connections
    of the robot file ``robot`` (default: those of ``pivotctl emulate egm``), as ``pivotctl deploy --driver
    egm`` sets it up: the limits of ``robot``, else the built-in ones, tightened where the policy was trained
    tighter (a looser contract is refused), at EGM's 250 Hz unless the file sets the period. The sockets
    are bound here (:class:`~pivotctl.robots.driver.DriverFault` if one cannot be); the cell connects when
    the loop runs. Returns the loop and what closes the sockets."""
    from pivotctl.robots.abb_cell import open_abb_cell
    from pivotctl.robots.connections import check_timing, load_connections

    spec = policy.spec
    cell = spec.scene
    limits = policy_limits(robot, cell, spec.smoothing, egm=True)
    connections = load_connections(robot)
    check_timing(connections, limits.period, str(robot) if robot else "the robot file")
    driver, sensor = open_abb_cell(connections, limits)

    def close() -> None:
        driver.close()
        sensor.close()

    loop = DeployLoop(policy.act, spec.observation, cell, driver, sensor, CellJoints(cell, part),
                      Smoother(limits) if smoothing else None, trace=trace, part=cell.part(part), cancel=policy.cancel)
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
    :param deadline: the longest wait for the policy's action, s (default :data:`POLICY_DEADLINE_SILENCE` of the
        driver's silence; :data:`LOCKSTEP_DEADLINE` for a driver without one).
    :param cancel: stops a policy run in flight once its deadline has passed (``LearnedPolicy.cancel``), or None.
    """

    def __init__(self, policy: Policy, observation: str, scene: Scene, driver: Driver,
                 sensor: PartSensor, joints: CellJoints, smoother: Smoother | None, trace: RolloutTrace | None = None,
                 part_pose: Callable[[], Pose] | None = None, part: Part | None = None, deadline: float | None = None,
                 cancel: Callable[[], None] | None = None) -> None:
        self.policy, self.observation, self.scene, self.part = policy, observation, scene, part
        self.interface = PolicyInterface(observation, scene)
        """What the policy sees and what its actions command, as in the env it was trained in."""
        self._silence = driver.silence
        """The driver's silence (fixed for a driver), read once: the cycle checks it before every write."""
        if deadline is None:
            deadline = LOCKSTEP_DEADLINE if self._silence is None else POLICY_DEADLINE_SILENCE * self._silence
        self.deadline = deadline
        self.cancel = cancel
        self._inference: DeadlineCall | None = None
        self.trace, self.part_pose = trace, part_pose
        self.driver, self.sensor, self.joints, self.smoother = driver, sensor, joints, smoother
        self.limits: RobotLimits = driver.limits
        self._setpoint = np.zeros(len(JOINTS))
        self._target = np.zeros(len(JOINTS))
        self.sent: list[np.ndarray] = []
        """The setpoints streamed, after the held one the stream started from."""
        self.compute_times: list[float] = []
        """Per cycle, seconds from the cycle's start to its setpoint's write."""
        self.smoother_times: list[float] = []
        """Per cycle, seconds the smoother took."""
        self.act_times: list[float] = []
        """Per control step, seconds by which the policy's action (its call under the deadline, with the checks)
        delayed the step's first cycle."""
        self.late_actions = 0
        """Control steps whose action came after the loop had streamed a cycle toward the last target."""
        self._steps, self._error = 0, None
        self._where = "driver"
        """What the loop is calling: where a fault arose."""
        self._brake_notes: list[str] = []
        self._last_write: float | None = None
        """time.monotonic() of the last write (or of connect), for the check against the driver's silence."""
        self._stalled = False
        """Whether the loop ran past the driver's silence: from then on nothing is streamed."""

    def policy_settles(self, timeout: float) -> bool:
        """Whether the policy's worker thread is idle, waiting at most ``timeout`` s for a call that missed its
        deadline to return."""
        return self._inference is None or self._inference.settle(timeout)

    def run(self, target: float, duration: float, one_core: bool = False) -> DeployReport:
        """Pivot to ``target`` (deg) within ``duration`` seconds; whatever fails inside is a fault in the report.

        With ``one_core``, on the wall clock, the loop and the threads it starts keep to the core it runs on
        for the run (:func:`_pin_to_this_core`). A command whose process is the run's asks for it: threads that a
        library starts meanwhile (torch's pool, say) keep that core after the run, which a longer-lived process
        (a test session) would not want."""
        self.sent, self._steps, self._error, self._where, self._brake_notes = [], 0, None, "driver", []
        self._last_write, self._stalled, self.late_actions = None, False, 0
        faults: list[str] = []
        switch = sys.getswitchinterval()
        sys.setswitchinterval(min(switch, SWITCH_INTERVAL_CYCLES * self.limits.period))
        pinned = _pin_to_this_core() if one_core and self._silence is not None else None
        self._inference = inference = DeadlineCall(self.policy, self.deadline, self.cancel, what="action")
        try:
            with _StopSignals() as signals:
                try:
                    try:
                        signals.armed = True
                        outcome = self._control(target, duration, inference)
                    finally:  # a signal before this disarms is a KeyboardInterrupt still caught below; none after it is
                        signals.armed = False
                except KeyboardInterrupt:
                    outcome = "interrupted"
                except Exception as exc:  # any failure: the robot must still brake and stop
                    outcome, faults = "fault", [f"{self._where}: {describe(exc)}"]
                faults += self._brake_and_stop(faults)
        finally:
            sys.setswitchinterval(switch)
            if pinned is not None:
                os.sched_setaffinity(0, pinned)
            if inference.busy:  # a call the run ended during (a fault, a signal): nothing will wait for it
                inference.abandon()
            inference.close()  # its thread ends now, or when a call past its deadline returns
        notes = self._notes() + self._brake_notes
        if self.late_actions:
            notes.append(f"{self.late_actions} actions came late: the stream went on toward the last target meanwhile")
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

    def _control(self, target: float, duration: float, inference: DeadlineCall) -> str:
        """Connect, then run control steps until the run ends, asking ``inference`` for each action; the outcome
        (success, timeout or dropped)."""
        scene = self.scene
        self._where = "driver"
        start = self.driver.connect()
        self._last_write = time.monotonic()  # the controller's silence may count from connect
        if not np.isfinite(start.commanded).all():
            raise ReadingError(f"the held setpoint {start.commanded.tolist()} is not finite")
        self.sent = [start.commanded.copy()]
        if self.smoother is not None:
            self._where = "smoother"
            self.smoother.reset(start.commanded)  # seeded from the held setpoint once; then it follows itself
        self._setpoint = start.commanded.copy()
        self._target = start.commanded.copy()
        policy = self.interface
        policy.reset(policy.actions.action(*self.joints.to_command(start.commanded)))  # the held setpoint, as an action
        for step in range(math.ceil(duration / scene.sim.control_dt) + 1):
            state = self._observe()
            self._record(step, state, target)
            self._error = error = rules.angle_error(state.part_angle, target)
            if step > 0:
                policy.count(state, error, target)
            if not state.held:
                return "dropped"
            if policy.succeeded:
                return "success"
            if step * scene.sim.control_dt >= duration:
                break
            streamed = self._act(inference, policy.observe(state, target, self.part))
            for _ in range(cycles_in_step(step, self.limits.period, scene.sim.control_dt) - streamed):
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

    def _act(self, inference: DeadlineCall, obs: np.ndarray) -> int:
        """Give the policy's action for ``obs`` to the smoother; the cycles streamed while it was awaited.

        On the wall clock the loop waits for the action at most :data:`ACTION_WAIT_CYCLES` of a cycle at a
        time, and streams the cycle's setpoint toward the last target in between (the robot never holds a
        cycle for the policy), until the action comes or the deadline passes: then the brake continues the
        stream as it is. In lock-step it waits for the whole deadline: the robot waits for the loop."""
        begin = time.perf_counter()
        self._where = "observation"
        if not np.isfinite(obs).all():
            raise ReadingError(f"the observation {obs.tolist()} is not finite")
        self._where = "policy"
        inference.submit(obs)
        wait = self.deadline if self._silence is None else ACTION_WAIT_CYCLES * self.limits.period
        streamed, delay = 0, None
        while not (answer := inference.result(wait))[0]:
            if time.perf_counter() - begin >= self.deadline or self._silence is None:
                raise inference.expire()
            delay = time.perf_counter() - begin if delay is None else delay
            self._cycle()  # the stream goes on toward the last target while the policy computes
            self._where, streamed = "policy", streamed + 1
        self.late_actions += streamed > 0
        action = np.asarray(answer[1], dtype=float)
        if action.shape != (2,) or not np.isfinite(action).all():
            raise PolicyError(f"the policy returned {action.tolist()}, not two finite numbers; the robot holds")
        target = self.joints.from_command(*self.interface.decode(action))
        self._target = target
        if self.smoother is None:
            self._setpoint = target
        else:
            self._where = "smoother"
            self.smoother.set_target(target)
        self.act_times.append(time.perf_counter() - begin if delay is None else delay)
        return streamed

    def _cycle(self) -> None:
        """Send this cycle's setpoint and wait for the next cycle."""
        begin = time.perf_counter()
        if self.smoother is not None:
            self._where = "smoother"
            self._setpoint = self.smoother.update()
            self.smoother_times.append(time.perf_counter() - begin)
        self._write(self._setpoint)
        self.compute_times.append(time.perf_counter() - begin)
        self.driver.wait()

    def _write(self, setpoint: np.ndarray) -> None:
        """Send ``setpoint``, unless the loop has been silent past the driver's silence (:class:`Stall`)."""
        now, silence = time.monotonic(), self._silence
        if silence is not None and self._last_write is not None and now - self._last_write > silence:
            self._where, self._stalled = "loop", True
            raise Stall(f"the loop ran {(now - self._last_write) * 1e3:.0f} ms late, past the robot's "
                        f"{silence * 1e3:g} ms silence; no motion streamed after it (the controller stops the robot "
                        "itself)")
        self._where = "driver"
        self.driver.write(setpoint)
        self._last_write = now
        self.sent.append(setpoint)

    def _brake_and_stop(self, known: list[str]) -> list[str]:
        """Bring the setpoints to rest within the limits in at most :data:`BRAKE_TIME`, and stop the driver.

        The faults met on the way, less those in ``known`` (a protective stop refuses the brake's setpoints
        with the reason it already gave). Without a smoother nothing brakes: the steps were the policy's own.
        After a :class:`Stall` nothing brakes either: the controller has stopped the robot on its own, and a
        setpoint after the gap would start it again.
        """
        faults, cycles = [], round(BRAKE_TIME / self.limits.period)
        try:
            if self._stalled:
                self._brake_notes.append("no brake streamed: the loop ran past the robot's silence, so the controller "
                                         "stops the robot itself; the driver was stopped")
            elif self.smoother is not None and self.sent:
                if not self._brake(self.smoother, cycles):
                    faults.append(f"brake: not at rest after {BRAKE_TIME:g} s; the driver's stop holds the robot")
                elif len(self.sent) > 1:  # a stream that moved and came to rest ends on that setpoint, held
                    for _ in range(math.ceil(REST_HOLD / self.limits.period - 1e-9)):
                        self._send(self.sent[-1])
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
        self._write(setpoint)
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
        acting = np.array(self.act_times) * 1e6
        period_us = self.limits.period * 1e6

        def percentiles(values: np.ndarray, prefix: str) -> dict[str, float]:
            if not len(values):
                return {}
            return {f"{prefix}median_us": float(np.median(values)), f"{prefix}p99_us": float(np.percentile(values, 99)),
                    f"{prefix}max_us": float(values.max())}

        overruns = int((compute > period_us).sum())
        return {"period_us": period_us, **percentiles(compute, ""), **percentiles(smoothing, "smoother_"),
                **percentiles(acting, "act_"),
                "overruns": overruns, "overrun_share": overruns / max(len(compute), 1),
                "late_cycles": getattr(self.driver, "late_cycles", 0),
                "skipped_messages": getattr(self.driver, "skipped_messages", 0), "late_actions": self.late_actions,
                "ignored_datagrams": getattr(self.driver, "ignored_datagrams", 0)}

    def _notes(self) -> list[str]:
        if self.smoother is None:
            return ["no smoothing: the policy's setpoints were streamed as they are"]
        notes = []
        if self.smoother.clamped:
            notes.append(f"{self.smoother.clamped} targets clamped into the joint limits less the margin")
        if self.smoother.rejected:
            notes.append(f"{self.smoother.rejected} non-finite targets rejected")
        return notes


def _pin_to_this_core() -> set[int] | None:
    """Keep the calling thread, and the threads it starts from now on (the policy's worker), on the core it
    runs on now; the cores it had before, to restore, or None where that cannot be done. On the wall clock
    the loop hands each observation to the worker and waits for its action: on one core that hand-off is
    a switch between two threads, on two it wakes an idle core first, which costs more than the policy."""
    try:
        before = os.sched_getaffinity(0)
        core = int(Path("/proc/thread-self/stat").read_text().rsplit(")", 1)[1].split()[36])
        os.sched_setaffinity(0, {core})
    except (OSError, ValueError, IndexError, AttributeError):  # not Linux, or a core this thread may not use
        return None
    return before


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
