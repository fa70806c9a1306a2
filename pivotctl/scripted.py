"""A scripted pivoting controller that uses knowledge of the model: the reference to beat.

It loosens the grip to a few times the force at which the part would slide out, swings the arm so
that gravity turns the part towards the target (the part hangs at ``-arm angle`` relative to the
gripper), clamps as the part passes through the success zone, and holds. With
:data:`~pivotctl.tunings.TILTED` it first tilts the arm with the grip closed for a far target, so
that the part falls towards hanging with momentum once released. Its tunings are plain data in
:mod:`pivotctl.tunings`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from pivotctl import rules
from pivotctl.interface import Actions, observation_fields
from pivotctl.scene import Part, Scene
from pivotctl.tunings import JUMPING, SMOOTHED, Tuning

if TYPE_CHECKING:
    from pivotctl.env import PivotEnv

TILT_FRACTION, TILT_SPEED = 0.8, 120.0
"""The tilt ends once the arm has come this fraction of the way and slowed below this speed (deg/s):
under load the arm servo settles a few degrees short of its setpoint, so it never gets all the way."""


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
    :param tuning: the grip margin and the growth of the push (one of :data:`pivotctl.tunings.TUNINGS`).
    :param gain: extra arm setpoint per degree of remaining error, which pushes the part past the
        friction that would stop it short of hanging straight. Near the target that is too little
        to break static friction, so a push summed from the error while loose adds to it.
    """

    def __init__(self, scene: Scene, part: str | Part = "1", tuning: Tuning = JUMPING, gain: float = 0.3) -> None:
        self.limit = scene.arm.joint_limit_deg
        self.actions = Actions.for_scene(scene)
        """What its arm setpoints and grip fractions are as actions (the inverse of the policy interface's decoding)."""
        held = scene.part(part) if isinstance(part, str) else part
        self.tuning = tuning
        self.grip_swing = loose_grip(scene, held, tuning.margin)
        self.grip_release = loose_grip(scene, held, tuning.release_margin)
        self.grip_fine = loose_grip(scene, held, tuning.fine_margin)
        self.fine_error = tuning.fine_error
        self.gain, self.integral = gain, tuning.integral
        self.grip_loose = self.grip_swing
        self.target = 0.0
        self.push = 0.0
        self.clamped_at: float | None = None
        self.tilting = False
        self.last_error: float | None = None

    @classmethod
    def for_env(cls, env: PivotEnv, believed: Scene | None = None, tuning: Tuning | None = None) -> ScriptedController:
        """The controller for ``env``, tuned for how its setpoints move (or with ``tuning``) and for the cell it believes:
        ``believed`` and its part of the name ``env`` holds, or by default ``env``'s own cell and the
        part it holds this episode (an oracle: it knows the true mass and friction; in a randomized
        env, the part drawn, but the nominal friction and gains)."""
        tuning = tuning or (SMOOTHED if env.smoother is not None else JUMPING)
        if believed is None:
            return cls(env.scene, env.part, tuning)
        return cls(believed, env.part_name, tuning)

    def reset(self, target: float) -> None:
        """Start a new episode towards ``target`` (deg)."""
        self.target = target
        self.push = 0.0
        self.clamped_at = None
        self.tilting = self.tuning.tilt_from is not None and abs(target) >= self.tuning.tilt_from
        self.grip_loose = self.grip_release if self.tilting else self.grip_swing
        self.last_error = None

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The next action ``[arm, grip]`` in the env's normalized action space."""
        f = observation_fields(obs)
        if "arm_angle" not in f:
            raise ValueError("the scripted controller needs the 'full' observation (with the arm angle)")
        error, band = f["error"], rules.success_band(self.target)
        if self.tilting:
            goal = float(np.clip(-self.target, -self.limit, self.limit))
            if abs(f["arm_angle"]) < TILT_FRACTION * abs(goal) or abs(f["arm_velocity"]) >= TILT_SPEED:
                self.last_error = error
                return np.array(self.actions.action(goal, 1.0), dtype=np.float32)
            self.tilting = False
        if self.clamped_at is None and self._in_clamping_zone(f, band):
            self.clamped_at = f["arm_angle"]
        elif self.clamped_at is not None and abs(error) > band:
            self.clamped_at = None
        if self.clamped_at is not None:
            arm, grip = self.clamped_at, 1.0
        else:
            self.push = float(np.clip(self.push + self.integral * error, -self.limit, self.limit))
            arm = float(np.clip(-self.target + self.gain * error + self.push, -self.limit, self.limit))
            grip = self.grip_fine if abs(error) < self.fine_error else self.grip_loose
        self.last_error = error
        return np.array(self.actions.action(arm, grip), dtype=np.float32)

    def _in_clamping_zone(self, f: dict[str, float], band: float) -> bool:
        """Whether to clamp now: the error within half the success band, or with a clamp lead, the
        error predicted that far ahead, or the target crossed since the last step."""
        error, lead = f["error"], self.tuning.clamp_lead
        in_zone = abs(error) <= 0.5 * band
        if in_zone or lead is None:
            return in_zone
        crossed = self.last_error is not None and np.sign(error) != np.sign(self.last_error)
        return abs(error + f["part_velocity"] * lead) <= 0.5 * band or bool(crossed)
