"""The cell on an ABB robot: joint R over EGM and the finger stroke over the gripper's Modbus TCP,
as one position-streaming :class:`Driver` (the cycle is the controller's, 4 ms at 250 Hz).

The gripper is written only when the requested stroke moves by one of its 256 positions, and read
once per cycle, so that the Modbus round trips stay a fraction of the cycle.
"""

from __future__ import annotations

import math

import numpy as np

from pivotctl.robots.driver import Driver, DriverFault, JointState
from pivotctl.robots.egm import EgmArm
from pivotctl.robots.gripper import ModbusGripper, to_position, to_stroke
from pivotctl.robots.limits import RobotLimits


class AbbCell(Driver):
    """Joint R streamed by ``arm`` (EGM) and the finger by ``gripper`` (Modbus TCP) within ``limits``."""

    def __init__(self, limits: RobotLimits, arm: EgmArm, gripper: ModbusGripper) -> None:
        self.limits, self.arm, self.gripper = limits, arm, gripper
        self._requested: int | None = None
        self._finger = 0.0
        self._previous: tuple[float, np.ndarray] | None = None
        self._t0 = 0

    def connect(self) -> JointState:
        status = self.gripper.connect()
        self.arm.connect()
        self._requested, self._finger = status.requested, to_stroke(status.position, self.gripper.travel)
        self._t0 = self.arm.feedback.time_ms
        return self.read()

    def read(self) -> JointState:
        now = (self.arm.feedback.time_ms - self._t0) / 1000
        position = np.array([self.arm.measured(), self._finger])
        velocity = np.zeros(2)
        if self._previous is not None and now > self._previous[0]:
            velocity = (position - self._previous[1]) / (now - self._previous[0])
        self._previous = (now, position)
        commanded = np.array([self.arm.planned(), to_stroke(self._requested or 0, self.gripper.travel)])
        return JointState(time=now, position=position, velocity=velocity, commanded=commanded)

    def write(self, setpoint: np.ndarray) -> None:
        r, finger = (float(v) for v in setpoint)
        if not (math.isfinite(r) and math.isfinite(finger)):
            raise DriverFault(f"a setpoint that is not finite: {setpoint.tolist()}")
        self.arm.write(r)
        position = to_position(finger, self.gripper.travel)
        if position != self._requested:
            self.gripper.command(finger)
            self._requested = position

    def wait(self) -> None:
        self.arm.wait()
        self._finger = self.gripper.stroke()

    def stop(self) -> None:
        """Stop streaming: the controller holds R where it was sent last, and the gripper holds its request."""

    def close(self) -> None:
        self.arm.endpoint.close()
        self.gripper.close()
