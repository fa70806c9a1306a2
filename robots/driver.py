"""The interface of a position-streaming robot driver, and the faults it reports.

Industrial controllers that accept external motion take one joint position setpoint per fixed
cycle: UR's RTDE ``servoJ`` at 500 Hz, ABB's EGM at 250 Hz, KUKA's RSI at 250 Hz (4 ms). The
client's loop is the same for all of them::

    driver.connect()
    state = driver.read()                  # the held setpoint seeds the smoother
    while running:
        driver.write(smoother.update())    # one setpoint for this cycle
        driver.wait()                      # until the next cycle starts
        state = driver.read()
    driver.stop()
    driver.close()

A real driver is one new module implementing :class:`Driver` (RTDE: ``initPeriod``/``servoJ``/
``waitPeriod``/``servoStop``; EGM: the UDP sensor messages). The controller, not the client,
enforces the robot's limits: a setpoint it will not follow raises :class:`ProtectiveStop` with the
controller's reason, and a client that falls silent for :attr:`Driver.silence` is stopped by the
controller's watchdog.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from pivotctl.robots.limits import RobotLimits


class DriverFault(RuntimeError):
    """The robot stopped or cannot be reached; the message says why."""


class ProtectiveStop(DriverFault):
    """The controller refused a setpoint or its watchdog fired, and stopped the robot."""


@dataclass(frozen=True)
class JointState:
    """The measured joints, in setpoint order (:data:`robots.limits.JOINTS`)."""

    time: float
    """Controller time since connect, s."""
    position: np.ndarray
    velocity: np.ndarray
    commanded: np.ndarray
    """The setpoint the controller holds now (RTDE's target_q). A stream must start from it: for a
    gripper squeezing a part it lies inside the part, short of the measured jaw position."""


class Driver(abc.ABC):
    """A robot that follows one joint position setpoint per cycle of ``limits.period`` seconds."""

    limits: RobotLimits

    @property
    def period(self) -> float:
        """The fixed cycle, s."""
        return self.limits.period

    @property
    @abc.abstractmethod
    def silence(self) -> float | None:
        """Seconds without a setpoint after which the controller stops the robot on its own, or None where
        wall time does not matter (a simulation in lock-step with the client). A client that was silent
        longer (stopped, stalled) must not stream a motion after the gap: the robot has already stopped."""

    @abc.abstractmethod
    def connect(self) -> JointState:
        """Open the connection and return the measured state; the robot holds still until the first write."""

    @abc.abstractmethod
    def read(self) -> JointState:
        """The latest measured joint state."""

    @abc.abstractmethod
    def write(self, setpoint: np.ndarray) -> None:
        """The setpoint for the current cycle. The first must continue from ``read().commanded``."""

    @abc.abstractmethod
    def wait(self) -> None:
        """Return when the next cycle starts."""

    @abc.abstractmethod
    def stop(self) -> None:
        """End streaming; the robot holds where it is."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the connection."""
