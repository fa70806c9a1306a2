"""The cell's streamed joints in robot units, against the task's units.

The robot streams joint R in rad and the finger stroke in m (0 open, the travel closed); the task
speaks of the arm angle in deg, a grip fraction in [0, 1] and the finger opening d_dist in m.
"""

from __future__ import annotations

import math

import numpy as np

from pivotctl.backends.base import State
from pivotctl.backends.geometry import finger_rest_offset
from pivotctl.scene import Scene


class CellJoints:
    """Conversions between the task's commands and readings and the joint vector ``[R, finger]``."""

    def __init__(self, scene: Scene, part: str) -> None:
        self.travel = scene.gripper.travel
        self.open_opening = 2 * (finger_rest_offset(scene, scene.part(part)) - scene.gripper.tip_radius)
        """The finger opening with both fingers at stroke zero, m."""

    def from_command(self, arm_deg: float, grip: float) -> np.ndarray:
        """The joint vector of an arm setpoint (deg) and a grip fraction."""
        return np.array([math.radians(arm_deg), grip * self.travel])

    def to_command(self, joints: np.ndarray) -> tuple[float, float]:
        """The arm setpoint (deg) and grip fraction of a joint vector."""
        return math.degrees(joints[0]), joints[1] / self.travel

    def from_state(self, state: State) -> np.ndarray:
        """The measured joint vector in a state record."""
        return np.array([math.radians(state.arm_angle), (self.open_opening - state.finger_opening) / 2])

    def opening(self, stroke: float) -> float:
        """The finger opening (d_dist, m) at a finger stroke (m)."""
        return self.open_opening - 2 * stroke
