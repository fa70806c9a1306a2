"""ABB EGM (Externally Guided Motion): joint streaming over UDP with the controller's protobuf messages.

The robot controller is the UDP client. Every cycle (4 ms at 250 Hz) it sends an ``EgmRobot`` message
to the PC's port: a header (sequence number, controller time in ms, message type), the measured and
the planned joints in degrees, the motor state and RAPID's execution state. The PC answers each with
an ``EgmSensor`` message (a header and the joint target in degrees), sent to the address the robot's
message came from.

The messages are abb-robot-client's compiled ones. The socket is this module's own, so that it binds
where it is told (127.0.0.1 unless a cell says otherwise) and a packet that is not an EGM robot
message is an :class:`EgmError`, never a crash. The PC's endpoint ignores (and counts) such a packet,
and any from another address than the controller's, within the bounds of its wait for the controller;
once the controller's first message has come, its socket is connected to the controller's address, so
that the kernel itself discards every other sender's datagrams before they take any room in the socket's
buffer: nothing another program sends, not even a sustained flood, can end, hurry or stall a stream, a
brake included, nor crowd the controller's messages out.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from abb_robot_client._egm_protobuf import egm_pb2
from google.protobuf.message import DecodeError

from pivotctl.robots.connections import EGM_PORT, LOCALHOST, MAX_AXES
from pivotctl.robots.driver import DriverFault
from pivotctl.robots.udp import MAX_READS, SEQUENCE_MOD, is_ahead, listen

MAX_PACKET = 4096
"""Largest datagram taken as an EGM message, bytes: a robot message with every field is a few hundred."""

_DATA = egm_pb2.EgmHeader.MessageType.Value("MSGTYPE_DATA")
_CORRECTION = egm_pb2.EgmHeader.MessageType.Value("MSGTYPE_CORRECTION")
_MOTORS_ON = egm_pb2.EgmMotorState.MotorStateType.Value("MOTORS_ON")
_MOTORS_OFF = egm_pb2.EgmMotorState.MotorStateType.Value("MOTORS_OFF")
_RAPID_RUNNING = egm_pb2.EgmRapidCtrlExecState.RapidCtrlExecStateType.Value("RAPID_RUNNING")
_RAPID_STOPPED = egm_pb2.EgmRapidCtrlExecState.RapidCtrlExecStateType.Value("RAPID_STOPPED")
_MCI_RUNNING = egm_pb2.EgmMCIState.MCIStateType.Value("MCI_RUNNING")
_MCI_STOPPED = egm_pb2.EgmMCIState.MCIStateType.Value("MCI_STOPPED")


class EgmError(DriverFault):
    """A datagram that is not the EGM message expected; the message says what is wrong with it."""


class ControllerStopped(DriverFault):
    """The controller stopped sending, its motors are off, RAPID or the EGM motion stopped: nothing more
    can be streamed to it, not even a brake."""


@dataclass(frozen=True)
class RobotFeedback:
    """What one ``EgmRobot`` message says. Angles in degrees, as EGM sends them."""

    sequence: int
    time_ms: int
    """The controller's time stamp in the header, ms."""
    measured: np.ndarray
    """Joint angles the controller measured (``feedBack``)."""
    planned: np.ndarray
    """Joint angles the controller is moving to (``planned``)."""
    motors_on: bool
    rapid_running: bool
    egm_running: bool = True
    """The EGM motion runs (``mciState`` MCI_RUNNING; a message without the field counts as running)."""


def encode_robot(feedback: RobotFeedback) -> bytes:
    """The ``EgmRobot`` datagram for ``feedback``: what a controller (or the emulator) sends."""
    message = egm_pb2.EgmRobot()
    message.header.seqno, message.header.tm, message.header.mtype = feedback.sequence, feedback.time_ms, _DATA
    message.feedBack.joints.joints.extend(float(a) for a in feedback.measured)
    message.planned.joints.joints.extend(float(a) for a in feedback.planned)
    message.motorState.state = _MOTORS_ON if feedback.motors_on else _MOTORS_OFF
    message.rapidExecState.state = _RAPID_RUNNING if feedback.rapid_running else _RAPID_STOPPED
    message.mciState.state = _MCI_RUNNING if feedback.egm_running else _MCI_STOPPED
    return message.SerializeToString()


def decode_robot(data: bytes) -> RobotFeedback:
    """An ``EgmRobot`` datagram's content, or :class:`EgmError` saying why it is not one."""
    message = _parse(egm_pb2.EgmRobot(), data, "EGM robot message")
    if not message.HasField("header") or message.header.mtype != _DATA:
        raise EgmError("not an EGM robot message: its header is missing or not of type DATA")
    if not (message.HasField("feedBack") and message.feedBack.HasField("joints")):
        raise EgmError("an EGM robot message without measured joints")
    measured = _joints(message.feedBack.joints.joints, "measured")
    planned = _joints(message.planned.joints.joints, "planned") if message.planned.HasField("joints") else measured
    if len(planned) != len(measured):
        raise EgmError(f"an EGM robot message with {len(measured)} measured joints and {len(planned)} planned")
    return RobotFeedback(sequence=message.header.seqno, time_ms=message.header.tm, measured=measured, planned=planned,
                         motors_on=message.motorState.state == _MOTORS_ON,
                         rapid_running=message.rapidExecState.state == _RAPID_RUNNING,
                         egm_running=not message.HasField("mciState") or message.mciState.state == _MCI_RUNNING)


def encode_sensor(sequence: int, time_ms: int, joints: Sequence[float]) -> bytes:
    """The ``EgmSensor`` datagram that sets the joint target (degrees): what the PC answers."""
    if not all(math.isfinite(a) for a in joints):
        raise EgmError(f"a joint target that is not finite: {list(joints)}")
    message = egm_pb2.EgmSensor()
    message.header.seqno, message.header.tm, message.header.mtype = sequence % SEQUENCE_MOD, time_ms, _CORRECTION
    message.planned.joints.joints.extend(float(a) for a in joints)
    return message.SerializeToString()


def decode_sensor(data: bytes) -> tuple[int, int, np.ndarray]:
    """An ``EgmSensor`` datagram's sequence number, time stamp (that of the robot message it answers, ms) and
    joint target (degrees): what the controller reads."""
    message = _parse(egm_pb2.EgmSensor(), data, "EGM sensor message")
    if not message.HasField("header") or message.header.mtype != _CORRECTION:
        raise EgmError("not an EGM sensor message: its header is missing or not of type CORRECTION")
    if not message.planned.HasField("joints"):
        raise EgmError("an EGM sensor message without a joint target")
    return message.header.seqno, message.header.tm, _joints(message.planned.joints.joints, "target")


def _parse(message, data: bytes, what: str):
    """``message`` filled from ``data``, refused when too large or not protobuf."""
    if len(data) > MAX_PACKET:
        raise EgmError(f"a datagram of {len(data)} bytes is not an {what} (at most {MAX_PACKET})")
    try:
        message.ParseFromString(data)
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise EgmError(f"a datagram that is not an {what}: {exc}") from None
    return message


def _joints(values: Sequence[float], what: str) -> np.ndarray:
    """A message's joint angles: one to :data:`MAX_AXES`, all finite."""
    if not 1 <= len(values) <= MAX_AXES:
        raise EgmError(f"an EGM message with {len(values)} {what} joints (1 to {MAX_AXES})")
    joints = np.array(values, dtype=float)
    if not np.isfinite(joints).all():
        raise EgmError(f"an EGM message whose {what} joints are not finite: {joints.tolist()}")
    return joints


class EgmEndpoint:
    """The PC's side of EGM: receives the controller's messages on ``host:port`` and answers each.

    The first EGM robot message fixes the controller's address, and the socket is then connected to it: the
    kernel discards what any other address sends from then on (it is neither read nor counted), so a flood
    from elsewhere cannot fill the socket's buffer and crowd out the controller's messages. A datagram read
    that is not from the controller (one that came before the connection) or not an EGM robot message is
    ignored and counted in ``ignored``: another program on the network (or a stray sender) must not end a
    stream, nor cut a brake short. A message from the controller whose
    sequence number is not ahead of the newest received (allowing for the wrap at 2**32) is an
    :class:`EgmError`: EGM needs a point-to-point link, and one that reorders or repeats datagrams is not one.
    """

    def __init__(self, host: str = LOCALHOST, port: int = EGM_PORT) -> None:
        self._socket = listen(host, port, EgmError, "EGM")
        self._robot: tuple[str, int] | None = None
        self._last: int | None = None
        self._sent = 0
        self.skipped = 0
        """Messages skipped because a newer one was waiting."""
        self.ignored = 0
        """Datagrams read and ignored: not an EGM robot message, or from another address than the controller's
        (those that came before its first message; the connected socket receives no later ones)."""

    @property
    def address(self) -> tuple[str, int]:
        """Where this endpoint listens (the port is the one bound, if 0 was asked for)."""
        return self._socket.getsockname()

    def receive(self, timeout: float) -> RobotFeedback | None:
        """The newest message, waiting up to ``timeout`` seconds for one; None if none came.

        Messages that queued up while the PC was busy are read and checked, and all but the newest are
        skipped (counted in ``skipped``): answering an old one would act on a state cycles out of date,
        and would keep the PC that many cycles behind the controller from then on. Other datagrams
        neither end the wait early (the cycle keeps the controller's pace) nor prolong it: until a message
        comes the wait ends at ``timeout`` whatever arrives, and after one at most :data:`MAX_READS` more
        datagrams are read. An error the connected socket reports (the controller's port was closed, and
        an answer to it refused) is no message: the wait goes on.
        """
        deadline = time.monotonic() + timeout
        newest, reads, after = None, 0, 0
        while after < MAX_READS:
            if newest is None:
                left = deadline - time.monotonic()
                if left <= 0 and reads:  # the whole timeout waited (and at least one read tried)
                    return None
                self._socket.settimeout(max(left, 1e-6))
            else:
                self._socket.setblocking(False)
                after += 1
            reads += 1
            try:
                data, sender = self._socket.recvfrom(MAX_PACKET + 1)
            except (TimeoutError, BlockingIOError):
                return newest
            except ConnectionRefusedError:  # reported once per refused answer; the next read waits on
                continue
            feedback = self._take(data, sender)
            if feedback is not None:
                self.skipped += newest is not None
                newest = feedback
        return newest

    def _take(self, data: bytes, sender: tuple[str, int]) -> RobotFeedback | None:
        """A received datagram's message, checked to be ahead of the last; None (counted) if it is not from the
        controller or not an EGM robot message."""
        if self._robot is not None and sender != self._robot:
            self.ignored += 1
            return None
        try:
            feedback = decode_robot(data)
        except EgmError:
            self.ignored += 1
            return None
        if self._last is not None and not is_ahead(feedback.sequence, self._last):
            raise EgmError(f"EGM messages out of order: sequence {feedback.sequence} came after {self._last}")
        self._last = feedback.sequence
        if self._robot is None:  # the controller's address: from here the kernel discards every other sender's
            self._socket.connect(sender)
            self._robot = sender
        return feedback

    def send(self, joints: Sequence[float], time_ms: int) -> None:
        """Answer the controller (at the address its messages come from) with the joint target, degrees.

        A send that the connected socket fails with the refusal of an earlier answer (the controller's port
        was closed meanwhile) is tried once more, as that error has then been taken; one refused again is a
        lost answer, as on an unconnected socket: the controller's silence is what ends the stream.
        """
        if self._robot is None:
            raise EgmError("no EGM robot message received yet: the controller's address is unknown")
        self._sent += 1
        data = encode_sensor(self._sent, time_ms, joints)
        try:
            self._socket.send(data)
        except ConnectionRefusedError:
            with contextlib.suppress(ConnectionRefusedError):
                self._socket.send(data)

    def close(self) -> None:
        """Stop listening."""
        self._socket.close()


@dataclass(frozen=True)
class EgmAxis:
    """Which robot axis is the cell's joint R, and how its angle maps: ``axis = sign * R + offset`` (deg)."""

    index: int = 5
    """0-based axis in EGM's joint list: 5 is axis 6, the wrist's last."""
    sign: float = 1.0
    offset_deg: float = 0.0


class EgmArm:
    """The cell's joint R streamed to an ABB robot over EGM; every other axis is held where it was.

    The controller sets the cycle: :meth:`wait` returns when its next message has come. A message that
    does not come within ``period`` x 1.5 is counted in ``lost`` and the cycle goes on, the controller
    holding the last target; ``silence`` seconds without one, or a message saying the motors are off
    or RAPID has stopped, is a :class:`DriverFault`.
    """

    def __init__(self, endpoint: EgmEndpoint, axis: EgmAxis = EgmAxis(), period: float = 0.004,
                 silence: float = 0.1, pose: Sequence[float] | None = None, tolerance_deg: float = 1.0) -> None:
        self.endpoint, self.axis, self.period, self.silence = endpoint, axis, period, silence
        self.pose, self.tolerance_deg = pose, tolerance_deg
        self.feedback: RobotFeedback | None = None
        self._held: np.ndarray | None = None
        self._heard = 0.0
        self.lost = 0

    def connect(self, timeout: float = 5.0) -> float:
        """Wait for the controller's first message; the planned angle of R, rad (a stream starts there)."""
        feedback = self.endpoint.receive(timeout)
        if feedback is None:
            raise DriverFault(f"no EGM message from the controller within {timeout:g} s on "
                              f"{self.endpoint.address[0]}:{self.endpoint.address[1]}")
        self._accept(feedback)
        if not self.axis.index < len(feedback.planned):
            raise DriverFault(f"the robot streams {len(feedback.planned)} axes; axis {self.axis.index + 1} is not one")
        if self.pose is not None:
            self._check_pose(feedback.planned)
        self._held = feedback.planned.copy()
        return self.planned()

    def _check_pose(self, planned: np.ndarray) -> None:
        """The axes other than R must be within ``tolerance_deg`` of the pose before any is streamed."""
        if len(planned) != len(self.pose):
            raise DriverFault(f"the robot streams {len(planned)} axes and the pivoting pose has {len(self.pose)}")
        for i, (at, wanted) in enumerate(zip(planned, self.pose, strict=True)):
            if i != self.axis.index and abs(at - wanted) > self.tolerance_deg:
                raise DriverFault(f"axis {i + 1} is at {at:.2f} deg, not the pivoting pose's {wanted:.2f} deg "
                                  f"(within {self.tolerance_deg:g}): move the robot to the pose before streaming")

    def measured(self) -> float:
        """R as the controller measured it in its latest message, rad."""
        return self._to_r(self._latest().measured)

    def planned(self) -> float:
        """R as the controller is moving to in its latest message, rad."""
        return self._to_r(self._latest().planned)

    def write(self, r: float) -> None:
        """The target of R for this cycle, rad: the held axes with R's set."""
        if self._held is None:
            raise DriverFault("EGM stream not connected")
        target = self._held.copy()
        target[self.axis.index] = self.axis.sign * math.degrees(r) + self.axis.offset_deg
        self.endpoint.send(target, self._latest().time_ms)

    def wait(self) -> RobotFeedback:
        """The controller's next message (or, when it is late, the latest one, its loss counted)."""
        feedback = self.endpoint.receive(1.5 * self.period)
        if feedback is not None:
            self._accept(feedback)
            return feedback
        self.lost += 1
        silent = time.monotonic() - self._heard
        if silent > self.silence:
            raise ControllerStopped(f"the EGM controller stopped sending: nothing for {silent * 1000:.0f} ms")
        return self._latest()

    def _accept(self, feedback: RobotFeedback) -> None:
        if not feedback.motors_on:
            raise ControllerStopped("the robot's motors are off")
        if not feedback.rapid_running:
            raise ControllerStopped("the robot's RAPID program has stopped")
        if not feedback.egm_running:
            raise ControllerStopped("the controller's EGM motion has stopped (mciState not MCI_RUNNING)")
        self.feedback, self._heard = feedback, time.monotonic()

    def _latest(self) -> RobotFeedback:
        if self.feedback is None:
            raise DriverFault("EGM stream not connected")
        return self.feedback

    def _to_r(self, joints: np.ndarray) -> float:
        return math.radians((joints[self.axis.index] - self.axis.offset_deg) / self.axis.sign)


class Axes(Protocol):
    """What an :class:`EgmController` moves: the robot's axes, in degrees."""

    def cycle(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """Run one cycle; the measured axes, the planned ones, and whether RAPID still runs."""

    def target(self, joints: np.ndarray, sequence: int) -> None:
        """The PC's joint target arrived, with its message's sequence number."""


class InstantAxes:
    """Axes that are at once where they were sent; every target is kept in ``targets``."""

    def __init__(self, start: Sequence[float]) -> None:
        self.joints = np.array(start, dtype=float)
        self.targets: list[np.ndarray] = []

    def cycle(self) -> tuple[np.ndarray, np.ndarray, bool]:
        return self.joints, self.joints, True

    def target(self, joints: np.ndarray, sequence: int) -> None:
        self.targets.append(joints)
        self.joints = joints


LOCKSTEP_WAIT = 5
"""Cycles a lock-step controller waits for the PC's answer before it goes on without one."""
ROUND_TRIPS_KEPT = 65_536
"""Round trips a controller keeps (about 4 minutes at 250 Hz); older ones are dropped."""


class EgmController(threading.Thread):
    """The controller's side of EGM on this machine, for the emulator and tests.

    Each cycle it runs ``axes`` one cycle, sends an ``EgmRobot`` message to the PC at ``pc`` and takes the
    target the PC answers with. In ``realtime`` a message leaves every ``period`` on the wall clock, as a
    real controller's does; otherwise (lock-step) the next cycle starts as soon as the answer has come, or
    after :data:`LOCKSTEP_WAIT` cycles without one, so a simulated robot runs as fast as the PC answers
    and a busy machine does not change its run: a PC whose message was lost answers again after its own
    wait (1.5 cycles for :class:`EgmArm`).

    ``loss`` is the share of the datagrams dropped each way; ``jitter`` delays each message by up to that
    many seconds (less than the period, so the messages stay in order). ``stop_after`` is the messages
    before it falls silent, ``motors_off_after`` those before it reports the motors off. It counts the
    cycles (``cycles``) and the answers its link dropped (``dropped``), and keeps each answer's round trip,
    from its message's sending to the answer's arrival (``round_trips``, s).
    """

    def __init__(self, pc: tuple[str, int], axes: Axes | Sequence[float], period: float = 0.004,
                 realtime: bool = True, loss: float = 0.0, jitter: float = 0.0, stop_after: int | None = None,
                 motors_off_after: int | None = None, seed: int = 0, host: str = LOCALHOST) -> None:
        super().__init__(name="egm-controller", daemon=True)
        if not (0 <= loss < 1 and 0 <= jitter < period):
            raise ValueError("the loss must be in [0, 1) and the jitter in [0, period)")
        self.pc, self.period, self.realtime, self.loss, self.jitter = pc, period, realtime, loss, jitter
        self.axes = axes if hasattr(axes, "cycle") else InstantAxes(axes)
        self.stop_after, self.motors_off_after = stop_after, motors_off_after
        self.cycles = self.dropped = self.trips = 0
        self.round_trips: deque[float] = deque(maxlen=ROUND_TRIPS_KEPT)
        """The latest round trips, s; ``trips`` counts every one since the start."""
        self._rng = np.random.default_rng(seed)
        self._sent_at: deque[tuple[int, float]] = deque(maxlen=64)
        self.error: Exception | None = None
        """What ended the thread, if it failed."""
        self._done = threading.Event()
        self._socket = listen(host, 0, EgmError, "the EGM PC's answers")

    def run(self) -> None:
        try:
            self._run()
        except Exception as exc:  # noqa: BLE001 - kept for the thread that waits on this one
            self.error = exc

    def _run(self) -> None:
        next_send = time.perf_counter()
        while not self._done.is_set() and (self.stop_after is None or self.cycles < self.stop_after):
            measured, planned, running = self.axes.cycle()
            if self.jitter:
                _sleep(self._rng.uniform(0.0, self.jitter))
            motors = self.motors_off_after is None or self.cycles < self.motors_off_after
            sequence, time_ms = self.cycles % SEQUENCE_MOD, round(self.cycles * self.period * 1000) % SEQUENCE_MOD
            if self._rng.random() >= self.loss:
                feedback = RobotFeedback(sequence, time_ms, measured, planned, motors, running)
                with contextlib.suppress(OSError):  # as a controller does: a send that fails is a lost message
                    self._socket.sendto(encode_robot(feedback), self.pc)
            self._sent_at.append((time_ms, time.perf_counter()))
            self.cycles += 1
            next_send = next_send + self.period if self.realtime else time.perf_counter() + LOCKSTEP_WAIT * self.period
            self._answers(next_send)
            if not self.realtime:
                next_send = time.perf_counter()

    def _answers(self, deadline: float) -> None:
        """Take the PC's answers until ``deadline`` (perf_counter; lock-step: until the first)."""
        answered = False
        while (left := deadline - time.perf_counter()) > 0 and not (answered and not self.realtime):
            self._socket.settimeout(left)
            try:
                data = self._socket.recv(MAX_PACKET + 1)
            except TimeoutError:
                break
            except OSError:  # an error some systems report for a PC that went away: nothing was received
                continue
            arrived = time.perf_counter()
            if self._rng.random() < self.loss:
                self.dropped += 1
                continue
            try:
                sequence, time_ms, target = decode_sensor(data)
            except EgmError:  # a real controller ignores what it cannot read, and holds
                continue
            answered = True
            trips = [arrived - sent for tm, sent in self._sent_at if tm == time_ms]
            self.round_trips.extend(trips)
            self.trips += len(trips)
            self.axes.target(target, sequence)

    def stop(self) -> None:
        """Stop sending and close the socket."""
        self._done.set()
        if self.is_alive():
            self.join(2)
        self._socket.close()


def _sleep(seconds: float) -> None:
    """Wait ``seconds``, spinning for the last millisecond (sleep alone overshoots by tens of microseconds)."""
    deadline = time.perf_counter() + seconds
    if seconds > 1e-3:
        time.sleep(seconds - 1e-3)
    while time.perf_counter() < deadline:
        pass
