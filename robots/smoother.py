"""Setpoint shaping with ruckig: from the policy's joint targets to one limited setpoint per driver cycle.

The policy names a target every control step (10 ms); the driver wants a setpoint every cycle
(2 ms at 500 Hz) that moves within each joint's velocity, acceleration and jerk limits. Ruckig's
online trajectory generator computes, from the current position, velocity and acceleration, the
time-optimal motion to the latest target and samples it once per cycle. The smoother feeds its own
output back as the next cycle's state (``pass_to_input``) and reads the measured state only at
start: the measured state is noisy and lags, and re-seeding from it every cycle would make the
setpoint stream jump.

Ruckig's profile search can fail on exact boundary cases (a move of exactly ``2 a^3 / j^2`` from
rest, which round limits and clamped targets meet in practice); the smoother then moves the target
by a ten-millionth of the joint's range and asks once more.

Community ruckig ignores position limits, so targets are clamped to the joint range less a margin
before they reach it. A target that is not finite is rejected: the smoother brakes to a stand-still
(ruckig's velocity interface, target velocity zero) and holds.
"""

from __future__ import annotations

import math

import numpy as np
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig, RuckigError, Synchronization

from pivotctl.robots.limits import JOINTS, RobotLimits

REST_VELOCITY = 1e-6
"""Joint speed below which the smoother counts as at rest, in joint units per second."""
NUDGE = 1e-7
"""Fraction of a joint's range by which a target is moved when ruckig fails on it."""


class SmootherError(RuntimeError):
    """Ruckig could not produce the next setpoint."""


class Smoother:
    """One jerk-limited setpoint per driver cycle towards the latest target.

    :param limits: the driver's cycle and the joints' limits.
    :param margin: targets are clamped to each joint's range shrunk by this fraction of it at both ends.
    """

    def __init__(self, limits: RobotLimits, margin: float = 0.005) -> None:
        n = len(JOINTS)
        self.limits = limits
        self._otg = Ruckig(n, limits.period)
        self._inp, self._out = InputParameter(n), OutputParameter(n)
        self._inp.max_velocity = limits.array("max_velocity").tolist()
        self._inp.max_acceleration = limits.array("max_acceleration").tolist()
        self._inp.max_jerk = limits.array("max_jerk").tolist()
        # Each joint moves on its own time-optimal profile: a synchronized, slowed-down profile could overshoot.
        self._inp.synchronization = Synchronization.No
        lower, upper = limits.array("lower"), limits.array("upper")
        span = upper - lower
        self.lower, self.upper = lower + margin * span, upper - margin * span
        self._nudge = NUDGE * span
        self.clamped = 0
        """Targets clamped into the range so far."""
        self.rejected = 0
        """Non-finite targets rejected so far."""
        self.nudged = 0
        """Targets moved by a hair because ruckig failed on them."""
        self.holding = False
        self._zeros = [0.0] * n

    def reset(self, position: np.ndarray, velocity: np.ndarray | None = None) -> None:
        """Start from the measured joint state, aiming to stay where the joints are."""
        position = np.asarray(position, dtype=float)
        velocity = np.zeros_like(position) if velocity is None else np.asarray(velocity, dtype=float)
        if position.shape != (len(JOINTS),) or not (np.isfinite(position).all() and np.isfinite(velocity).all()):
            raise SmootherError(f"cannot start from the measured state {position.tolist()}, {velocity.tolist()}")
        inp = self._inp
        inp.current_position, inp.current_velocity = position.tolist(), velocity.tolist()
        inp.current_acceleration = self._zeros
        inp.target_position = np.clip(position, self.lower, self.upper).tolist()
        inp.target_velocity = inp.target_acceleration = self._zeros
        inp.control_interface = ControlInterface.Position
        self.holding = False

    def set_target(self, target: np.ndarray) -> str | None:
        """Aim at the joint vector ``target``; a note when it was clamped or rejected."""
        target = np.asarray(target, dtype=float)
        if target.shape != (len(JOINTS),) or not np.isfinite(target).all():
            self.rejected += 1
            self.hold()
            return f"rejected the target {target.tolist()}: not a finite joint vector; holding"
        clipped = np.clip(target, self.lower, self.upper)
        self._inp.control_interface = ControlInterface.Position
        self._inp.target_position = clipped.tolist()
        self.holding = False
        if (clipped != target).any():
            self.clamped += 1
            return f"clamped the target {target.tolist()} to {clipped.tolist()} (joint limits less the margin)"
        return None

    def hold(self) -> None:
        """Brake to a stand-still within the limits and stay there."""
        inp = self._inp
        inp.control_interface = ControlInterface.Velocity
        inp.target_velocity = inp.target_acceleration = self._zeros
        self.holding = True

    def update(self) -> np.ndarray:
        """The next cycle's setpoint; :class:`SmootherError` if ruckig fails."""
        failure = self._step()
        if failure is not None and self._inp.control_interface == ControlInterface.Position:
            self.nudged += 1
            target = np.array(self._inp.target_position)
            self._inp.target_position = np.clip(target + np.where(target > self.lower, -1, 1) * self._nudge,
                                                self.lower, self.upper).tolist()
            failure = self._step()
        if failure is not None:
            raise SmootherError(f"ruckig: {failure}")
        setpoint = self._out.new_position
        if not all(map(math.isfinite, setpoint)):  # math, not numpy: this runs every cycle on two numbers
            raise SmootherError(f"ruckig produced a non-finite setpoint {setpoint}")
        self._out.pass_to_input(self._inp)
        return np.array(setpoint)

    def _step(self) -> str | None:
        """One ruckig update; why it failed, or None."""
        try:
            result = self._otg.update(self._inp, self._out)
        except RuckigError as exc:
            return str(exc).strip()
        return None if result in (Result.Working, Result.Finished) else result.name

    @property
    def position(self) -> np.ndarray:
        """The last setpoint (or the start position)."""
        return np.array(self._inp.current_position)

    @property
    def at_rest(self) -> bool:
        """Whether the setpoint stream has come to a stand-still."""
        return bool(np.abs(self._inp.current_velocity).max() < REST_VELOCITY
                    and np.abs(self._inp.current_acceleration).max() < REST_VELOCITY / self.limits.period)
