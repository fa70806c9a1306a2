"""A scripted pivoting controller that uses knowledge of the model: the reference to beat.

It loosens the grip to a few times the force at which the part would slide out, swings the arm so
that gravity turns the part towards the target (the part hangs at ``-arm angle`` relative to the
gripper), clamps as the part passes through the success zone, and holds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pivotctl import rules
from pivotctl.scene import Part, Scene

if TYPE_CHECKING:
    from pivotctl.env import PivotEnv

SCRIPTED = "scripted"
"""The name that stands for this controller wherever a command or a sweep takes a controller or a policy."""


@dataclass(frozen=True)
class Tuning:
    """How loose the grip goes and how fast the arm's push grows, for one kind of setpoint stream."""

    margin: float
    """Loose grip force over the force at which the part slides out."""
    integral: float
    """Extra arm setpoint per degree of error and control step, summed while loose."""
    fine_margin: float
    """The margin within ``fine_error`` deg of the target, where the part barely swings."""
    fine_error: float = 2.0


JUMPING = Tuning(margin=5.0, integral=0.2, fine_margin=2.0)
"""Setpoints as the policy gives them: the arm's steps swing the part hard. With margin 2, parts 1 and
3 slid out at +-30..40 deg; 4 to 6 pivoted parts 1-3 to every target on both simulators (5 is the
middle). The push then grows 0.2 deg per degree of error each step: a learned policy imitates a
push that grows this fast far better than one of 0.02 (92-97% against 71-89% of the fixed targets
after cloning), and the controller still pivots parts 1-3 everywhere on both simulators. Within 2 deg
of the target the grip loosens to margin 2: at 5, part 3 half a degree off target 0 stuck until the
arm had tilted 15 deg (170 control steps), a slow ramp that cloned policies did not reproduce; at 2 it
turns at once."""
SMOOTHED = Tuning(margin=2.0, integral=0.02, fine_margin=2.0)
"""Ruckig-smoothed setpoints, which turn the part gently: at margin 3 or more the friction left stops
part 3 short at +-40 deg, where the arm is at its joint limit, and a push growing at 0.2 overshoots
and drops a third of the parts."""


def loose_grip(scene: Scene, part: Part, margin: float = JUMPING.margin) -> float:
    """Grip fraction whose nominal force is ``margin`` times the force at which ``part`` slides out.

    Two fingertips hold the weight by sliding friction: ``2 mu F > m g``. The finger servo turns the
    position error past contact into force: ``F = kp (grip * travel - clearance)``.
    """
    g = abs(scene.sim.gravity)
    force = margin * part.mass * g / (2 * scene.contact.sliding)
    gripper = scene.gripper
    return min(1.0, (gripper.clearance + force / gripper.kp) / gripper.travel)


class ScriptedController:
    """Loosen, swing, clamp, hold. Acts on ``full`` observations with the position actuator.

    :param scene: the cell the controller is tuned for.
    :param part: the part held: a catalog name, or the part itself (as drawn for a randomized episode).
    :param tuning: the grip margin and the growth of the push (:data:`JUMPING` or :data:`SMOOTHED`).
    :param gain: extra arm setpoint per degree of remaining error, which pushes the part past the
        friction that would stop it short of hanging straight. Near the target that is too little
        to break static friction, so a push summed from the error while loose adds to it.
    """

    def __init__(self, scene: Scene, part: str | Part = "1", tuning: Tuning = JUMPING, gain: float = 0.3) -> None:
        self.limit = scene.arm.joint_limit_deg
        held = scene.part(part) if isinstance(part, str) else part
        self.grip_loose = loose_grip(scene, held, tuning.margin)
        self.grip_fine, self.fine_error = loose_grip(scene, held, tuning.fine_margin), tuning.fine_error
        self.gain, self.integral = gain, tuning.integral
        self.target = 0.0
        self.push = 0.0
        self.clamped_at: float | None = None

    @classmethod
    def for_env(cls, env: PivotEnv, believed: Scene | None = None) -> ScriptedController:
        """The controller for ``env``, tuned for how its setpoints move and for the cell it believes:
        ``believed`` and its part of the name ``env`` holds, or by default ``env``'s own cell and the
        part it holds this episode (an oracle: it knows the true mass and friction)."""
        tuning = SMOOTHED if env.smoother is not None else JUMPING
        if believed is None:
            return cls(env.scene, env.part, tuning)
        return cls(believed, env.part_name, tuning)

    def reset(self, target: float) -> None:
        """Start a new episode towards ``target`` (deg)."""
        self.target = target
        self.push = 0.0
        self.clamped_at = None

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The next action ``[arm, grip]`` in the env's normalized action space."""
        f = rules.observation_fields(obs)
        if "arm_angle" not in f:
            raise ValueError("the scripted controller needs the 'full' observation (with the arm angle)")
        error, band = f["error"], rules.success_band(self.target)
        if self.clamped_at is None and abs(error) <= 0.5 * band:
            self.clamped_at = f["arm_angle"]
        elif self.clamped_at is not None and abs(error) > band:
            self.clamped_at = None
        if self.clamped_at is not None:
            arm, grip = self.clamped_at, 1.0
        else:
            self.push = float(np.clip(self.push + self.integral * error, -self.limit, self.limit))
            arm = float(np.clip(-self.target + self.gain * error + self.push, -self.limit, self.limit))
            grip = self.grip_fine if abs(error) < self.fine_error else self.grip_loose
        return np.array([arm / self.limit, 2.0 * grip - 1.0], dtype=np.float32)
