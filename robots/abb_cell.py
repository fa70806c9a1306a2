"""The cell on an ABB robot: joint R over EGM and the finger stroke over the gripper's Modbus TCP,
as one position-streaming :class:`Driver` (the cycle is the controller's, 4 ms at 250 Hz).

The gripper cannot hold the cycle up: its Modbus round trips run in a thread of their own
(:class:`~pivotctl.robots.gripper.GripperLink`), and the cycle gives each at most
:data:`GRIPPER_WAIT_CYCLES` of a cycle to end. A request, written only when the requested stroke moves
by one of its 256 positions, goes before the arm's target, and the status is read once a cycle, after
the controller's message: over loopback each round trip ends well within its wait, so the cycle sees
what a blocking call would have; a slower one (a real gripper behind a serial gateway, see docs/howto/abb.md)
is taken a cycle later. A status older than the gripper's timeout is a fault: a gripper that never
answers costs each cycle no more than its waits until then, is reported once, and R streams on. The
joint state is measured once per cycle, and reads of it within the cycle cost nothing.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import numpy as np

from pivotctl.robots.connections import Connections
from pivotctl.robots.driver import Driver, DriverFault, JointState
from pivotctl.robots.egm import ControllerStopped, EgmArm, EgmAxis, EgmEndpoint
from pivotctl.robots.gripper import GripperError, GripperLink, ModbusGripper, to_position, to_stroke
from pivotctl.robots.limits import RobotLimits
from pivotctl.robots.part_stream import PartStreamError, UdpPartSensor
from pivotctl.robots.udp import SEQUENCE_MOD

GRIPPER_WAIT_CYCLES = 0.25
"""The longest a cycle waits for a gripper round trip, in cycles: several loopback round trips, and little
enough of the cycle that even two of them (a request, then the status) leave the arm's answer in time."""


class AbbCell(Driver):
    """Joint R streamed by ``arm`` (EGM) and the finger by ``gripper`` (Modbus TCP) within ``limits``.

    A fault raises once where it happens, and what still works goes on, so that the loop can brake: a
    gripper that failed or went silent is left holding its last request (the finger reads where it was
    last measured) while R streams; a datagram that is not the controller's costs nothing but its count (once
    the controller's first message has come, the kernel discards other senders' before they are read).
    A controller that stopped (:class:`ControllerStopped`) takes no more targets, so every later write and
    wait raises that again. ``part``, the cell's part sensor, is connected with the rest: :meth:`connect`
    waits for its first reading, so that no read of it during the run waits.
    """

    def __init__(self, limits: RobotLimits, arm: EgmArm, gripper: ModbusGripper, connect_timeout: float = 5.0,
                 part: UdpPartSensor | None = None) -> None:
        self.limits, self.arm, self.gripper, self.connect_timeout = limits, arm, gripper, connect_timeout
        self.part = part
        self._link: GripperLink | None = None
        self._requested: int | None = None
        self._t0 = 0
        self._state: JointState | None = None
        self._stopped: ControllerStopped | None = None
        self._gripper_lost = False

    def connect(self) -> JointState:
        status = self.gripper.connect()
        timeout = self.gripper.timeout  # the status may age up to the gripper's timeout; the cycles keep it fresh
        self._link = GripperLink(self.gripper, max_age=timeout, poll=timeout / 4).start(status)
        self.arm.connect(self.connect_timeout)
        if self.part is not None and not self.part.wait(self.part.max_age):
            raise PartStreamError(f"no part-angle reading received within {self.part.max_age * 1000:.0f} ms on "
                                  f"{self.part.address[0]}:{self.part.address[1]}")
        self._requested, self._t0 = status.requested, self.arm.feedback.time_ms
        self._measure(to_stroke(status.position, self.gripper.travel))
        return self.read()

    @property
    def silence(self) -> float:
        """The robot file's ``egm.silence_ms``, s: a PC silent for this long is stopped by the controller."""
        return self.arm.silence

    def read(self) -> JointState:
        """The state measured at the start of this cycle (reading it again reads the same)."""
        if self._state is None:
            raise DriverFault("the cell is not connected")
        return self._state

    @property
    def late_cycles(self) -> int:
        """Cycles whose controller message did not come in time (each held the last target)."""
        return self.arm.lost

    @property
    def skipped_messages(self) -> int:
        """Controller messages skipped because a newer one was waiting: cycles the PC fell behind."""
        return self.arm.endpoint.skipped

    @property
    def ignored_datagrams(self) -> int:
        """Datagrams on the EGM port read and ignored: not an EGM robot message, or from another sender than the
        controller before its first message connected the socket to it (the kernel discards any later ones)."""
        return self.arm.endpoint.ignored

    def write(self, setpoint: np.ndarray) -> None:
        if self._link is None:
            raise DriverFault("the cell is not connected")
        r, finger = (float(v) for v in setpoint)
        if not (math.isfinite(r) and math.isfinite(finger)):
            raise DriverFault(f"a setpoint that is not finite: {setpoint.tolist()}")
        position = to_position(finger, self.gripper.travel)
        if position != self._requested and not self._gripper_lost:
            self._link.request(finger)
            self._requested = position
            self._round_trip()  # the request goes before the arm's target, when the gripper is prompt
        with self._controller():
            self.arm.write(r)

    def wait(self) -> None:
        with self._controller():
            self.arm.wait()
        finger = self.read().position[1]
        try:
            if not self._gripper_lost:
                self._round_trip()
                with self._gripper():
                    finger = self._link.stroke()
        finally:
            self._measure(finger)

    def _round_trip(self) -> None:
        """Start a gripper round trip and give it at most :data:`GRIPPER_WAIT_CYCLES` to end."""
        self._link.kick()
        self._link.settle(GRIPPER_WAIT_CYCLES * self.limits.period)

    @contextlib.contextmanager
    def _controller(self) -> Iterator[None]:
        """A controller that stopped stays stopped: raise its fault again."""
        if self._stopped is not None:
            raise self._stopped
        try:
            yield
        except ControllerStopped as exc:
            self._stopped = exc
            raise

    @contextlib.contextmanager
    def _gripper(self) -> Iterator[None]:
        """A gripper that failed is not asked again."""
        try:
            yield
        except GripperError:
            self._gripper_lost = True
            raise

    def _measure(self, finger: float) -> None:
        """This cycle's state: the controller's message and the gripper's position, the rates by difference
        with the previous message's (over the controller's clock, which wraps at 2**32 ms)."""
        now = (self.arm.feedback.time_ms - self._t0) % SEQUENCE_MOD / 1000
        position = np.array([self.arm.measured(), finger])
        velocity = np.zeros(2)
        if self._state is not None:
            velocity = self._state.velocity  # no new message this cycle: the rates stay as they were
            if now > self._state.time:
                velocity = (position - self._state.position) / (now - self._state.time)
        commanded = np.array([self.arm.planned(), to_stroke(self._requested or 0, self.gripper.travel)])
        self._state = JointState(time=now, position=position, velocity=velocity, commanded=commanded)

    def stop(self) -> None:
        """Stop streaming: the controller holds R where it was sent last, and the gripper holds its request."""

    def close(self) -> None:
        self.arm.endpoint.close()
        if self._link is not None:
            self._link.close()
        else:
            self.gripper.close()


def open_abb_cell(connections: Connections, limits: RobotLimits) -> tuple[AbbCell, UdpPartSensor]:
    """The cell's driver and part sensor on the robot file's ``connections``, listening but not yet connected
    (:class:`DriverFault` if a port cannot be bound). The gripper's travel is the finger's upper limit."""
    egm, grip, part = connections.egm, connections.gripper, connections.part_sensor
    sensor = UdpPartSensor(part.host, part.port, max_age=part.max_age_ms / 1000)
    try:
        endpoint = EgmEndpoint(egm.host, egm.port)
    except DriverFault:
        sensor.close()
        raise
    arm = EgmArm(endpoint, EgmAxis(egm.axis - 1, egm.sign, egm.offset_deg), period=limits.period,
                 silence=egm.silence_ms / 1000, pose=egm.pose_deg, tolerance_deg=egm.pose_tolerance_deg)
    gripper = ModbusGripper(limits.joints["finger"].upper, grip.host, grip.port, grip.device_id,
                            timeout=grip.timeout_ms / 1000, speed=grip.speed, force=grip.force)
    return AbbCell(limits, arm, gripper, connect_timeout=egm.connect_timeout_s, part=sensor), sensor
