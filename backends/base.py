"""The small interface every simulator backend implements, and the state record it returns."""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Literal

from pivotctl.scene import Part, Scene

Actuator = Literal["position", "torque"]
ACTUATORS: tuple[Actuator, ...] = ("position", "torque")


@dataclass(slots=True)
class State:
    """What the cell's sensors report after a control step. Angles in degrees, lengths in metres."""

    time: float
    """Simulated time since reset, s."""
    arm_angle: float
    """Angle of joint R, deg."""
    arm_velocity: float
    """Angular velocity of joint R, deg/s."""
    finger_opening: float
    """Distance between the fingertips' surfaces (the paper's d_dist), m."""
    part_angle: float
    """The part's angle about the finger axis relative to the gripper (theta_part), deg."""
    part_velocity: float
    """The part's angular velocity relative to the gripper, deg/s."""
    held: bool
    """False once the part has slid out of the grasp (the paper's drop, negated)."""


class Backend(abc.ABC):
    """A simulated pivoting cell built from a :class:`Scene`.

    Commands are in task units: the arm command is a joint-R setpoint in degrees (position actuator)
    or a motor command in [-1, 1] (torque actuator); the grip command is the fraction of the finger
    stroke in [0, 1], 0 fully open, 1 fully closed.
    """

    name: str

    def __init__(self, scene: Scene, part: str = "1", actuator: Actuator = "position") -> None:
        if actuator not in ACTUATORS:
            raise ValueError(f"unknown actuator {actuator!r}; choose from {', '.join(ACTUATORS)}")
        self.scene = scene
        self.part_name = str(part)
        self.part: Part = scene.part(part)
        self.actuator = actuator
        self.commanded: tuple[float, float] = (0.0, 1.0)
        """The last (arm, grip) command: what the cell's servos are holding."""

    @property
    def control_dt(self) -> float:
        """Duration of one control step, s."""
        return self.scene.sim.control_dt

    @abc.abstractmethod
    def reset(self, arm_angle: float = 0.0, part_angle: float = 0.0, grip: float = 1.0) -> State:
        """Place the arm at ``arm_angle`` (deg), the part gripped at ``part_angle`` (deg, relative to
        the gripper), with the fingers closed to ``grip`` and the arm holding its position."""

    def command(self, arm: float, grip: float) -> None:
        """Set the actuator commands held over the following control steps."""
        self.commanded = (arm, grip)
        self._apply(arm, grip)

    @abc.abstractmethod
    def _apply(self, arm: float, grip: float) -> None:
        """Hand the commands to the simulator."""

    def step(self, n: int = 1) -> State:
        """Advance ``n`` control steps and return the state after them."""
        self.advance(n * self.scene.sim.n_substeps)
        return self.state()

    @abc.abstractmethod
    def advance(self, physics_steps: int) -> None:
        """Advance ``physics_steps`` physics steps (a driver's cycle can be shorter than the control
        step); read :meth:`state` afterwards only when it is needed."""

    @abc.abstractmethod
    def state(self) -> State:
        """The current state record."""

    @abc.abstractmethod
    def part_pose(self) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """The part's centre (m) and orientation (quaternion x, y, z, w) in the world frame."""

    @abc.abstractmethod
    def grip_force(self) -> float:
        """Mean normal force of a fingertip on the part, N (0 when not touching)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release simulator resources."""
