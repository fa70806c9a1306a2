"""The cell on an ABB robot: joint R over EGM and the finger stroke over the gripper's Modbus TCP,
as one position-streaming :class:`Driver` (the cycle is the controller's, 4 ms at 250 Hz).

The gripper is written only when the requested stroke moves by one of its 256 positions, and read
once per cycle, so that the Modbus round trips stay a fraction of the cycle; the joint state is
measured once per cycle too, and reads of it within the cycle cost nothing.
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
        self._t0 = 0
        self._state: JointState | None = None

    def connect(self) -> JointState:
        status = self.gripper.connect()
        self.arm.connect()
        self._requested, self._t0 = status.requested, self.arm.feedback.time_ms
        self._measure(to_stroke(status.position, self.gripper.travel))
        return self.read()

    def read(self) -> JointState:
        """The state measured at the start of this cycle (reading it again reads the same)."""
        if self._state is None:
            raise DriverFault("the cell is not connected")
        return self._state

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
        self._measure(self.gripper.stroke())

    def _measure(self, finger: float) -> None:
        """This cycle's state: the controller's message and the gripper's position, the rates by difference
        with the previous cycle's (over the controller's clock)."""
        now = (self.arm.feedback.time_ms - self._t0) / 1000
        position = np.array([self.arm.measured(), finger])
        velocity = np.zeros(2)
        if self._state is not None and now > self._state.time:
            velocity = (position - self._state.position) / (now - self._state.time)
        commanded = np.array([self.arm.planned(), to_stroke(self._requested or 0, self.gripper.travel)])
        self._state = JointState(time=now, position=position, velocity=velocity, commanded=commanded)

    def stop(self) -> None:
        """Stop streaming: the controller holds R where it was sent last, and the gripper holds its request."""

    def close(self) -> None:
        self.arm.endpoint.close()
        self.gripper.close()
