"""Task rules of the paper (section 3) as pure functions. Angles in degrees.

Equation numbers refer to the paper: the reward (3) and the success zone (4), whose second case is
misprinted there and read here as ``min(|theta_tgt| / 7, 3)`` for ``|theta_tgt| > 6``. What a policy
observes (eq. 2 and its extensions) is :mod:`pivotctl.interface`'s.
"""

from __future__ import annotations

SUCCESS_REWARD = 10.0
"""Paid once when the part has stayed in the zone for the hold time; the episode then ends."""


def integrate_error(integral: float, error: float, dt: float, bound: float) -> float:
    """The error integral after a control step of ``dt`` s observed ``error`` (deg): summed, held within
    +-``bound`` deg s (anti-windup)."""
    return min(max(integral + error * dt, -bound), bound)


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
