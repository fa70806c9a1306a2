"""The part's angle in the gripper comes from a sensor of its own, not from the robot's driver.

On a real cell that is a camera or a tactile sensor; the interface is one reading of the part's
angle and rate relative to the gripper and whether it is still held.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from pivotctl.robots.mock import MockDriver
from pivotctl.robots.mock_setup import HISTORY


@dataclass(frozen=True)
class PartReading:
    """The part relative to the gripper. Angles in degrees."""

    angle: float
    velocity: float
    """deg/s."""
    held: bool


class PartSensor(abc.ABC):
    """Where the part is in the gripper."""

    @abc.abstractmethod
    def read(self) -> PartReading:
        """The latest reading."""


class MockPartSensor(PartSensor):
    """Reads the part from a mock robot's plant, optionally with noise and a delay.

    :param robot: the mock robot whose plant holds the part.
    :param noise: standard deviation of the angle's noise, deg.
    :param delay: cycles by which the readings lag the plant.
    :param seed: seed of the noise.
    """

    def __init__(self, robot: MockDriver, noise: float = 0.0, delay: int = 0, seed: int = 0) -> None:
        if not 0 <= delay < HISTORY or noise < 0:
            raise ValueError(f"the sensor delay must be 0 to {HISTORY - 1} cycles and the noise >= 0")
        self.robot, self.noise, self.delay = robot, noise, delay
        self._rng = np.random.default_rng(seed)

    def read(self) -> PartReading:
        state = self.robot.plant_state(self.delay)
        return PartReading(angle=state.part_angle + self.noise * float(self._rng.normal()),
                           velocity=state.part_velocity, held=state.held)
