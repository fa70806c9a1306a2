"""An ABB cell on this machine, for rehearsing a deploy over real sockets: the controller's side of
EGM over a simulated plant, the gripper's Modbus TCP server, and the part sensor's UDP stream, all
on 127.0.0.1 (``pivotctl emulate egm``).

The plant is a :class:`~pivotctl.robots.mock.MockDriver` run in lock-step with the EGM cycles, so the
emulated controller enforces the robot file's limits as the mock does: a target beyond the joint
range or the velocity limit, or one that moves an axis the cell holds, stops the robot, and the
controller then reports RAPID stopped. The gripper moves its finger towards each request at its
speed (20 to 150 mm/s on a 2F-85 for rSP 0 to 255, scaled to the robot file's finger velocity).

The emulator serves one run after another. A run begins with the first target the PC sends and ends
when the PC has been silent for :data:`END_SILENCE_S` (deploy has stopped); the cell is then reset to
a fresh part in the gripper, perturbed by the next seed, for the next run. A new stream (the PC's
sequence numbers start again) before that silence ends the run too, and the next run goes on with the
cell as it is: the new deploy connected to it.

As ABB's controller ends an EGM session on its communication timeout, the emulated one ends the session
once the PC has sent no target for the robot file's ``egm.silence_ms``. A stream that had come to rest
has simply ended; one still moving R is stopped there, the stop reported with the velocity R was
stopped from, and the controller reports RAPID stopped. Either way a target that continues the old
stream (its sequence number ahead of the last) is refused, not followed, and counted; only a new stream
starts a new session.
"""

from __future__ import annotations

import contextlib
import math
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from pivotctl.errors import InputError
from pivotctl.robots.cell import CellJoints
from pivotctl.robots.connections import LOCALHOST, TABLES, Connections
from pivotctl.robots.driver import ProtectiveStop
from pivotctl.robots.egm import EgmController
from pivotctl.robots.gripper import (
    ACTIVATED,
    AT_POSITION,
    GripperCommand,
    GripperServer,
    GripperStatus,
    to_position,
    to_stroke,
)
from pivotctl.robots.limits import RobotLimits
from pivotctl.robots.mock import MockDriver, held_plant
from pivotctl.robots.part_stream import PartMessage, encode
from pivotctl.robots.udp import SEQUENCE_MOD, is_ahead
from pivotctl.scene import Scene

END_SILENCE_S = 0.5
"""Silence from the PC that ends a run: deploy has stopped (its longest pause while it runs is its 6 ms
wait for a lost message; a busy machine can add a few tens of ms)."""
MAX_STREAM_GAP = 3
"""The most PC cycles a target may be taken to cover when the targets before it were lost: the velocity
limit then allows that many cycles' travel. A larger gap in the PC's sequence numbers is not trusted."""
HELD_AXIS_TOLERANCE_DEG = 1e-3
"""How far the PC may move an axis the cell holds before the controller stops the robot."""
SLOWEST_SPEED = 20 / 150
"""A 2F-85's finger speed at rSP 0, as a share of that at 255 (20 and 150 mm/s)."""


class EmulatorError(InputError):
    """The emulator cannot run as asked (an address that is not this machine's loopback)."""


@dataclass
class RunReport:
    """One run as the emulated controller saw it."""

    run: int
    seed: int
    cycles: int = 0
    """Cycles from the PC's first target to its last."""
    late_cycles: int = 0
    """Of those, the cycles in which no target came from the PC (each held the last one)."""
    answers_dropped: int = 0
    """The PC's answers the emulated link lost (``--loss``)."""
    round_trip_ms: dict[str, float] = field(default_factory=dict)
    """From each message's sending to its answer's arrival: median, p99 and max, ms (of at most the
    last :data:`~pivotctl.robots.egm.ROUND_TRIPS_KEPT`)."""
    part_angle: float = 0.0
    held: bool = True
    stop: str | None = None
    """Why the robot stopped, if it did (a limit the PC broke, or the PC fell silent while R moved), else None:
    the PC ended the stream."""
    end_velocity_deg_s: float = 0.0
    """R's velocity in the last target the robot took, deg/s: 0 where the stream came to rest, else the
    velocity the robot was stopped from."""
    refused: int = 0
    """Targets the robot did not take: they came after it stopped, or after the session ended on silence."""
    continued: bool = False
    """Whether the run went on with the last run's cell: its deploy began before that run's silence ended."""


class EmulatedCell:
    """The robot axes and the gripper behind the emulated controller, over a plant holding ``part``.

    Implements :class:`~pivotctl.robots.egm.Axes` for the EGM controller (its thread) and the gripper
    model for the Modbus server (the server's thread); the gripper's state is shared under a lock.
    """

    def __init__(self, scene: Scene, part: str, plant: str, limits: RobotLimits, connections: Connections,
                 seed: int = 0, loss: float = 0.0, on_run: Callable[[RunReport], None] | None = None) -> None:
        self.scene, self.part, self.plant_name, self.limits = scene, part, plant, limits
        self.pose = np.array(connections.pose(), dtype=float)
        self.axis, self.sign, self.offset = connections.egm.axis - 1, connections.egm.sign, connections.egm.offset_deg
        self.silence = connections.egm.silence_ms / 1000
        """The controller's communication timeout, s: a session without a target for this long ends."""
        self.still = limits.joints["R"].max_jerk * limits.period**2 / 2
        """R's speed (rad/s, from the last two targets) up to which a stream the PC left had come to rest: what a
        stop at the jerk limit sheds in its last cycle. A faster one was still moving R."""
        self.joints = CellJoints(scene, part)
        self.loss, self.on_run = loss, on_run
        self.part_address = (connections.part_sensor.host, connections.part_sensor.port)
        self.runs: list[RunReport] = []
        self.controller: EgmController | None = None
        """Set by :func:`serve`: where the round trips and lost answers are counted."""
        self._rng = np.random.default_rng(seed)
        self._part_socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._part_socket.bind((LOCALHOST, 0))
        self._part_sequence = 0
        self._seed = seed
        self._gripper_lock = threading.Lock()
        self._reset(seed)

    def _reset(self, seed: int) -> None:
        """A fresh part in the closed gripper, the arm held at its start, perturbed by ``seed``."""
        plant = held_plant(self.plant_name, self.scene, self.part, seed)
        self.robot = MockDriver(plant, self.limits, self.joints, watchdog=10**9)  # the run's end is the silence
        state = self.robot.connect()
        self.current = RunReport(run=len(self.runs) + 1, seed=seed)
        """The run being served (or waiting for the PC's first target)."""
        self._target: float | None = None
        self._sequence_in: int | None = None
        self._accepted: int | None = None
        """The newest target's sequence number, and that of the last the robot took."""
        self._streaming, self._heard, self._silent, self._trailing_late = False, 0.0, 0, 0
        self._session_over = False
        """Whether the session ended on the PC's silence: the robot takes no target of this stream again."""
        self._taken, self._velocity = float(state.commanded[0]), 0.0
        """R in the last target the robot took (rad), and its velocity from the one before (rad/s)."""
        self._trips0 = self._dropped0 = 0
        with self._gripper_lock:
            self._finger = float(state.commanded[1])
            self._command = GripperCommand(position=to_position(self._finger, self.joints.travel))
            self._activated = True
            self._status = self._gripper_status(float(state.position[1]))

    # the EGM controller's side
    def cycle(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """One cycle: the newest target to the robot, the plant advanced, the part reading sent."""
        robot, report = self.robot, self.current
        if self._target is not None and (robot.stopped or self._session_over):
            report.refused += 1
            self._stop("a target after the EGM session ended on the PC's silence")
        elif self._target is not None:
            with self._gripper_lock:
                self._finger = self._finger_towards_request()
                finger = self._finger
            gap = self._stream_gap()
            try:  # a target lost on the way lets the next one move as far as the PC's stream did meanwhile
                robot.write(np.array([self._target, finger]), stream_cycles=gap)
                self._taken, self._velocity = self._target, (self._target - self._taken) / (gap * self.limits.period)
            except ProtectiveStop:
                pass  # the robot holds; the messages now report RAPID stopped
            self._accepted = self._sequence_in
        if self._streaming:
            report.cycles += 1
            if self._target is None:
                self._silent += 1
                if not robot.stopped:
                    report.late_cycles += 1
                    self._trailing_late += 1
            else:
                self._silent = self._trailing_late = 0
        self._target = None
        robot.wait()
        state = robot.read()
        self._send_part()
        with self._gripper_lock:
            self._status = self._gripper_status(float(state.position[1]))
        silent = time.perf_counter() - self._heard
        if self._streaming and not self._session_over and not robot.stopped and silent >= self.silence:
            self._time_out(silent)
        if self._streaming and silent >= max(END_SILENCE_S, self.silence):
            self._end_run()
            robot, state = self.robot, self.robot.read()
        return self._axes(state.position[0]), self._axes(state.commanded[0]), robot.fault is None

    def target(self, joints: np.ndarray, sequence: int) -> None:
        """The PC's joint target (deg): R for the robot at the next cycle; a held axis moved stops the robot."""
        self._heard = time.perf_counter()
        if not self._streaming:
            self._begin_run()
        elif self._sequence_in is not None and not is_ahead(sequence, self._sequence_in):
            self._new_stream()  # its sequence numbers started again: a new deploy, before the silence ended the run
        self._sequence_in = sequence
        if len(joints) != len(self.pose):
            self._stop(f"a target of {len(joints)} axes for a robot of {len(self.pose)}")
            return
        moved = [i + 1 for i in range(len(self.pose))
                 if i != self.axis and abs(joints[i] - self.pose[i]) > HELD_AXIS_TOLERANCE_DEG]
        if moved:
            self._stop(f"the target moves axis {moved[0]}, which the cell holds at {self.pose[moved[0] - 1]:g} deg")
            return
        self._target = math.radians((joints[self.axis] - self.offset) / self.sign)

    def _time_out(self, silent: float) -> None:
        """The PC sent no target for ``silent`` s, past the communication timeout: the session ends, and R, if
        the stream was still moving it, is stopped where it is."""
        self._session_over = True
        if abs(self._velocity) > self.still:
            self._stop(f"no target from the PC for {silent * 1000:.0f} ms (the EGM communication timeout is "
                       f"{self.silence * 1000:g} ms) with R moving at {math.degrees(self._velocity):+.1f} deg/s")

    def _new_stream(self) -> None:
        """End the run for a new deploy that came before the silence did. It connected to this cell as it is,
        so the next run goes on with it (the part where this run left it) rather than with a fresh part, in a
        session of its own: a robot the last stream's session stopped takes this stream's targets."""
        self._end_run(reset=False)
        self._accepted = None
        if self.robot.stopped:
            self.robot = MockDriver(self.robot.plant, self.limits, self.joints, watchdog=10**9)
            self._taken, self._velocity = float(self.robot.connect().commanded[0]), 0.0
        self._session_over = False
        self._begin_run()
        self.current.continued = True

    def _begin_run(self) -> None:
        """The PC's first target: the run starts, its round trips and lost answers counted from here."""
        self._streaming = True
        self._trips0 = self.controller.trips if self.controller else 0
        self._dropped0 = self.controller.dropped if self.controller else 0

    def _stream_gap(self) -> int:
        """The PC's cycles since the target the robot took last, when its sequence numbers can be trusted."""
        if self._accepted is None or self._sequence_in is None:
            return 1
        gap = (self._sequence_in - self._accepted) % SEQUENCE_MOD
        return gap if is_ahead(self._sequence_in, self._accepted) and gap <= MAX_STREAM_GAP else 1

    def _stop(self, reason: str) -> None:
        if not self.robot.stopped:
            self.robot.protective_stop(reason, raise_=False)

    def _axes(self, r: float) -> np.ndarray:
        axes = self.pose.copy()
        axes[self.axis] = self.sign * math.degrees(r) + self.offset
        return axes

    def _end_run(self, reset: bool = True) -> None:
        """Close the run (less the silence that ended it), report it, and (``reset``) hold a fresh part for the
        next."""
        report, robot = self.current, self.robot
        report.cycles -= self._silent
        report.late_cycles -= self._trailing_late
        report.stop = robot.fault.removeprefix("protective stop: ") if robot.fault else None
        report.end_velocity_deg_s = math.degrees(self._velocity)
        state = robot.plant_state()
        report.part_angle, report.held = state.part_angle, state.held
        if self.controller is not None:
            kept = min(self.controller.trips - self._trips0, len(self.controller.round_trips))
            trips = np.array(list(self.controller.round_trips)[len(self.controller.round_trips) - kept:]) * 1000
            if len(trips):
                report.round_trip_ms = {"median": float(np.median(trips)), "p99": float(np.percentile(trips, 99)),
                                        "max": float(trips.max())}
            report.answers_dropped = self.controller.dropped - self._dropped0
        self.runs.append(report)
        if self.on_run is not None:
            self.on_run(report)
        if reset:
            robot.close()
            self._reset(self._seed + len(self.runs))
        else:
            self.current = RunReport(run=len(self.runs) + 1, seed=report.seed)
            self._silent = self._trailing_late = 0

    def _send_part(self) -> None:
        state = self.robot.plant_state()
        self._part_sequence = (self._part_sequence + 1) % SEQUENCE_MOD
        if self._rng.random() < self.loss:
            return
        message = PartMessage(self._part_sequence, time.monotonic(), state.part_angle, state.part_velocity, state.held)
        try:
            self._part_socket.sendto(encode(message), self.part_address)
        except OSError:  # as a sensor does: a send that fails is a lost reading
            pass

    # the gripper's side
    def on_command(self, command: GripperCommand) -> None:
        """A request over Modbus: rACT cleared resets the gripper; set again, it activates, ending open."""
        with self._gripper_lock:
            if not command.activate:
                self._activated = False
            elif not self._activated:
                self._activated = True
                self._command = GripperCommand(position=0)
                return
            if command.go:
                self._command = command

    def status(self) -> GripperStatus:
        with self._gripper_lock:
            return self._status

    def _finger_towards_request(self) -> float:
        """The finger's setpoint moved towards the request by the gripper's speed for one cycle (lock held)."""
        if not self._activated:
            return self._finger
        command = self._command
        wanted = to_stroke(command.position, self.joints.travel)
        share = SLOWEST_SPEED + (1 - SLOWEST_SPEED) * command.speed / 255
        step = self.limits.joints["finger"].max_velocity * share * self.limits.period
        return float(np.clip(wanted, self._finger - step, self._finger + step))

    def _gripper_status(self, stroke: float) -> GripperStatus:
        """What the gripper reports with its finger measured at ``stroke`` (m; lock held)."""
        measured = to_position(stroke, self.joints.travel)
        requested = self._command.position
        moving = abs(to_stroke(requested, self.joints.travel) - self._finger) > 1e-9
        at = abs(measured - requested) <= 2
        state = 0 if moving else AT_POSITION if at else (2 if measured < requested else 1)
        return GripperStatus(activation=ACTIVATED if self._activated else 0, object=state, fault=0,
                             requested=requested, position=measured, current=0, go=self._command.go)

    def close(self) -> None:
        self.robot.close()
        self._part_socket.close()


@contextlib.contextmanager
def _ctrl_c_deferred() -> Iterator[None]:
    """Run the block whole: a Ctrl-C during it (main thread only) is raised once it has ended."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pressed: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: pressed.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if pressed:
        raise KeyboardInterrupt


def check_loopback(connections: Connections) -> None:
    """The emulator plays the cell on this machine only: every address in ``connections`` must be 127.0.0.1."""
    for name in TABLES:
        host = getattr(connections, name).host
        if host != LOCALHOST:
            raise EmulatorError(f"the emulator runs on 127.0.0.1 only; the robot file's [{name}] host is {host}")


def serve(cell: EmulatedCell, connections: Connections, realtime: bool, jitter: float, loss: float, seed: int,
          should_stop: Callable[[], bool], on_ready: Callable[[], None] | None = None) -> None:
    """Serve ``cell`` as the controller, the gripper and the part sensor until ``should_stop()``; ``on_ready``
    is called once all three are up."""
    check_loopback(connections)
    server = GripperServer(cell, LOCALHOST, connections.gripper.port).start()
    controller = None
    try:
        egm = connections.egm
        controller = EgmController((egm.host, egm.port), cell, period=cell.limits.period, realtime=realtime,
                                   loss=loss, jitter=jitter, seed=seed)
        cell.controller = controller
        controller.start()
        if on_ready is not None:
            on_ready()
        while controller.is_alive() and not should_stop():
            time.sleep(0.05)  # not join(): a Ctrl-C that interrupts a join marks a running thread ended
    finally:
        with _ctrl_c_deferred():  # a second Ctrl-C must not leave the controller's thread stepping a plant at exit
            if controller is not None:
                controller.stop()
            server.stop()
            cell.close()
    if controller.error is not None:
        raise controller.error
