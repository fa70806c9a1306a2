"""How the mock robot and its part sensor behave: ``pivotctl deploy``'s mock options, apart from the mock
itself so that a command checks them before numpy and the simulators load."""

from __future__ import annotations

from dataclasses import dataclass

HISTORY = 64
"""Cycles of plant states kept for delayed sensors."""


@dataclass(frozen=True)
class MockSetup:
    """How the mock robot and its part sensor behave (``pivotctl deploy``'s mock options, checked before the
    simulators load)."""

    plant: str = "mujoco"
    """The backend that simulates the robot and the part."""
    realtime: bool = False
    latency: int = 0
    """Cycles from a setpoint's arrival to its effect."""
    joint_noise: float = 0.0
    """Standard deviation of the measured joint R angle, deg."""
    sensor_noise: float = 0.0
    """Standard deviation of the part sensor's angle, deg."""
    sensor_delay: int = 0
    """Cycles by which the part sensor lags."""
    watchdog: int = 50
    """Cycles without a setpoint before the controller stops the robot."""
    seed: int = 0
    """Seeds the initial perturbation (as the env's reset with this seed) and the noise."""
