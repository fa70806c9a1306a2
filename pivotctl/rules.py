"""Task rules of the paper (section 3) as pure functions of a state record. Angles in degrees.

Equation numbers refer to the paper: the observation (2), the reward (3) and the success zone (4),
whose second case is misprinted there and read here as ``min(|theta_tgt| / 7, 3)`` for
``|theta_tgt| > 6``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from pivotctl.backends.base import State
from pivotctl.scene import Part

ObservationMode = Literal["paper", "full", "part", "command", "integral"]
OBSERVATION_MODES: tuple[ObservationMode, ...] = ("paper", "full", "part", "command", "integral")
_WITH_PART = ("part", "command", "integral")
"""The modes that describe the part held; each mode after ``full`` extends the one before."""
_WITH_COMMAND = ("command", "integral")

SUCCESS_REWARD = 10.0
"""Paid once when the part has stayed in the zone for the hold time; the episode then ends."""

# Fixed observation scales, so the policy sees values of order one without running statistics:
# errors, arm angle and target per 45 deg, finger opening in cm, angular velocities per 200 deg/s.
_SCALE_ANGLE, _SCALE_OPENING, _SCALE_RATE = 1 / 45, 100.0, 1 / 200
_FINE_ERROR = 3.0
"""Scale of the fine copy of the error in the ``full`` observation: the widest success band, deg."""
_ZONE_CLIP = 3.0
"""Bound of the zone-relative error in the ``part`` observation, in zone half-widths."""
_SCALE_SIZE = 1 / 0.2
"""Part dimensions per 0.2 m in the ``part`` observation."""
OBSERVATION_BOUND = 10.0
"""Scaled observations are clipped to +- this (2000 deg/s, 450 deg), reached only by a falling part."""
_SCALE_INTEGRAL = 1 / 22.5
"""The error integral per 22.5 deg s: the scripted teacher's push, which sums 0.02 deg per degree of error
and 10 ms control step (2 deg per deg s), then reads in the arm angle's units (per 45 deg)."""
INTEGRAL_BOUND = OBSERVATION_BOUND / _SCALE_INTEGRAL
"""The error integral is held within +- this (225 deg s), so that it never winds up beyond what the
observation shows."""


def integrate_error(integral: float, error: float, dt: float) -> float:
    """The error integral after a control step of ``dt`` s observed ``error`` (deg): summed, held within
    +-:data:`INTEGRAL_BOUND` deg s (anti-windup)."""
    return min(max(integral + error * dt, -INTEGRAL_BOUND), INTEGRAL_BOUND)


def success_band(target: float) -> float:
    """Half-width of the success zone around ``target`` (eq. 4), deg."""
    magnitude = abs(target)
    if magnitude <= 6:
        return magnitude / 7 + 0.3
    return min(magnitude / 7, 3.0)


def in_zone(error: float, target: float) -> bool:
    """Whether an error ``theta_part - theta_tgt`` lies inside the success zone of ``target``."""
    return abs(error) <= success_band(target)


def step_reward(error: float, target: float) -> float:
    """Per-step reward (eq. 3): ``-|error| / (100 eta)``, eta = 2 inside the zone and 1 outside."""
    eta = 2.0 if in_zone(error, target) else 1.0
    return -abs(error) / (100.0 * eta)


def drop_reward(steps_left: int, worst_error: float) -> float:
    """Reward for a drop with ``steps_left`` steps to go, ``worst_error`` the largest |error| of the episode so far.

    As if the part had been held still at its worst error for this step and every remaining one, and
    the success bonus lost too. That is never better than holding still at any error the episode has
    had, the current one included; and since a policy cannot lower the worst error of an episode, it
    cannot make a drop cheap by flinging the part past the target as it falls.
    """
    return -(steps_left + 1) * abs(worst_error) / 100.0 - SUCCESS_REWARD


def next_hold(hold: int, error: float, target: float) -> int:
    """The hold counter after a step: consecutive steps spent inside the zone."""
    return hold + 1 if in_zone(error, target) else 0


def succeeded(hold: int, hold_steps: int = 120) -> bool:
    """The episode succeeds once the part has stayed in the zone for ``hold_steps`` steps."""
    return hold >= hold_steps


def reward(error: float, target: float, hold: int, held: bool, step: int, worst_error: float,
           hold_steps: int = 120, max_steps: int = 4000) -> float:
    """The reward for the step numbered ``step`` (1-based) that left ``error`` and ``hold``.

    ``worst_error`` is the largest |error| of the episode up to and including this step.
    """
    if not held:
        return drop_reward(max_steps - step, worst_error)
    if succeeded(hold, hold_steps):
        return SUCCESS_REWARD
    return step_reward(error, target)


def terminated(hold: int, held: bool, hold_steps: int = 120) -> bool:
    """An episode ends early on success or on a drop."""
    return not held or succeeded(hold, hold_steps)


def truncated(step: int, max_steps: int = 4000) -> bool:
    """An episode is cut at the time limit of ``max_steps`` steps."""
    return step >= max_steps


def angle_error(part_angle: float, target: float) -> float:
    """``theta_part - theta_tgt`` wrapped to [-180, 180), deg."""
    return (part_angle - target + 180.0) % 360.0 - 180.0


def observation_size(mode: ObservationMode) -> int:
    """Length of the observation vector in ``mode``; KeyError for an unknown mode."""
    if mode not in OBSERVATION_MODES:
        raise KeyError(mode)
    return len(observation_layout(mode))


def observation_layout(mode: ObservationMode) -> list[dict[str, object]]:
    """What each element of the observation in ``mode`` is: its name, the unit of the raw value and the
    factor that scales it (element = raw x scale, then clipped), for whoever feeds a policy outside pivotctl."""
    layout: list[tuple[str, str, float]] = [
        ("error", "deg", _SCALE_ANGLE), ("finger_opening", "m", _SCALE_OPENING), ("arm_velocity", "deg/s", _SCALE_RATE),
        ("part_velocity", "deg/s", _SCALE_RATE), ("dropped", "1 if the part is not held", 1.0),
    ]
    if mode != "paper":
        layout += [("arm_angle", "deg", _SCALE_ANGLE), ("target", "deg", _SCALE_ANGLE),
                   ("fine_error", "deg, clipped to +-1 after scaling", 1 / _FINE_ERROR)]
    if mode in _WITH_PART:
        layout += [("part_mass", "kg", 1.0), ("part_length", "m", _SCALE_SIZE), ("part_width", "m", _SCALE_SIZE),
                   ("zone_error", f"half-widths of the success zone, clipped to +-{_ZONE_CLIP:g}", 1.0)]
    if mode in _WITH_COMMAND:
        layout += [("arm_command", "the arm action last sent, in [-1, 1]", 1.0),
                   ("grip_command", "the grip action last sent, in [-1, 1]", 1.0)]
    if mode == "integral":
        layout += [("error_integral", "deg s: the observed error summed over the episode's control steps so far, "
                    f"times the control step, held within +-{INTEGRAL_BOUND:g}", _SCALE_INTEGRAL)]
    return [{"name": name, "unit": unit, "scale": scale, "clip": OBSERVATION_BOUND} for name, unit, scale in layout]


def observation(state: State, target: float, mode: ObservationMode = "full", part: Part | None = None,
                command: tuple[float, float] | None = None, error_integral: float | None = None) -> np.ndarray:
    """The observation vector, scaled to order one.

    ``paper`` is eq. 2: ``[theta_part - theta_tgt, d_dist, theta_dot_grp, theta_dot_part, drop]``.
    ``full`` appends three values:

    - the arm angle theta_grp: with absolute arm setpoints as actions, a memoryless policy that sees
      only the error cannot tell which setpoint keeps the part where it is;
    - the target theta_tgt: the success zone's width depends on it (eq. 4), which the error alone
      cannot tell (the usual goal input of a goal-conditioned policy);
    - the error again at the zone's scale, per 3 deg and clipped to +-1: the coarse error spans
      +-80 deg, and a small MLP resolves the last degree far better from this second copy.

    ``part`` appends to ``full`` the held part's mass (kg), length and width (per 0.2 m), so that
    one policy can adapt to the part it holds, and the error per half-width of the success zone
    (clipped to +-3): the zone is 0.3 deg wide at target 0 and 3 deg at +-40, and where to clamp is
    one threshold on this value for every target.

    ``command`` appends to ``part`` the action last sent (arm and grip, in [-1, 1]): the setpoint the
    robot was told to reach, which the measured joints only approach through the smoother. A
    controller that holds a clamp, or sums a push, acts on what it commanded before; without it such
    behaviour is not a function of the observation, and a memoryless policy cannot imitate it (the
    scripted teacher's grip was cloned to an RMS error of 0.12 without it, 0.047 with it).

    ``integral`` appends to ``command`` the integral of the observed error over the episode so far
    (:func:`integrate_error`, per 22.5 deg s): the state of a PI controller. The scripted teacher
    pushes the arm by a sum of 0.02 deg per degree of error and step until the part breaks free of
    friction; a policy that must rebuild that sum from the command it last sent needs it to a hundredth
    of a degree, and a clone settled instead where its output met its input, the part stuck 1-4 deg
    short of small targets. Given the integral, the push is a plain function of the observation.
    """
    values = [
        angle_error(state.part_angle, target) * _SCALE_ANGLE,
        state.finger_opening * _SCALE_OPENING,
        state.arm_velocity * _SCALE_RATE,
        state.part_velocity * _SCALE_RATE,
        0.0 if state.held else 1.0,
    ]
    if mode != "paper":
        error = values[0] / _SCALE_ANGLE
        values += [state.arm_angle * _SCALE_ANGLE, target * _SCALE_ANGLE, min(max(error / _FINE_ERROR, -1.0), 1.0)]
    if mode in _WITH_PART:
        if part is None:
            raise ValueError(f"the {mode!r} observation needs the part held")
        zone = min(max(error / success_band(target), -_ZONE_CLIP), _ZONE_CLIP)
        values += [part.mass, part.length * _SCALE_SIZE, part.width * _SCALE_SIZE, zone]
    if mode in _WITH_COMMAND:
        if command is None:
            raise ValueError(f"the {mode!r} observation needs the action last sent")
        values += [*command]
    if mode == "integral":
        if error_integral is None:
            raise ValueError("the 'integral' observation needs the error integral")
        values.append(error_integral * _SCALE_INTEGRAL)
    bound = OBSERVATION_BOUND
    return np.array([min(max(v, -bound), bound) for v in values], dtype=np.float32)


def observation_fields(obs: np.ndarray) -> dict[str, float]:
    """The physical readings behind an observation vector (the inverse of :func:`observation`)."""
    fields = {
        "error": float(obs[0]) / _SCALE_ANGLE,
        "finger_opening": float(obs[1]) / _SCALE_OPENING,
        "arm_velocity": float(obs[2]) / _SCALE_RATE,
        "part_velocity": float(obs[3]) / _SCALE_RATE,
        "dropped": float(obs[4]),
    }
    if len(obs) > 5:
        fields["arm_angle"] = float(obs[5]) / _SCALE_ANGLE
        fields["target"] = float(obs[6]) / _SCALE_ANGLE
    return fields
