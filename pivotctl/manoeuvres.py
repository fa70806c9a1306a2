"""Scripted open-loop manoeuvres that probe a cell's grip: hold, closed swing, loosened swing, open.

They calibrate the gripper (``examples/calibrate.py``), specify the physics in the tests, and let
two backends be compared on the same motions.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from pivotctl.backends.base import Backend, State

LOOSE_GRIP = 0.225
"""A partly opened grip (fraction of the stroke, about 7 N per fingertip in MuJoCo): enough to carry
each catalog part, too little to stop it turning under gravity."""


def smooth(start: float, stop: float, duration: float) -> Callable[[float], float]:
    """A cosine ramp from ``start`` to ``stop`` (deg) over ``duration`` s, then still."""
    def setpoint(t: float) -> float:
        return start + (stop - start) * 0.5 * (1 - math.cos(math.pi * min(t, duration) / duration))
    return setpoint


def still(angle: float) -> Callable[[float], float]:
    """A constant setpoint."""
    return lambda t: angle


@dataclass(frozen=True)
class Manoeuvre:
    """An arm setpoint profile with a fixed grip, from a given gripped start."""

    name: str
    description: str
    arm_start: float
    """Arm angle at reset, deg."""
    part_start: float
    """Part angle relative to the gripper at reset, deg."""
    grip: float
    """Grip fraction held throughout (0 open, 1 closed)."""
    duration: float
    """s."""
    arm: Callable[[float], float]
    """Arm setpoint (deg) as a function of time (s)."""


STANDARD: tuple[Manoeuvre, ...] = (
    Manoeuvre("hold", "closed grip, arm still, part 20 deg off hanging", 0.0, 20.0, 1.0, 5.0, still(0.0)),
    Manoeuvre("swing", "closed grip, smooth sweep -38 to +38 deg in 2.5 s", -38.0, 0.0, 1.0, 3.0, smooth(-38.0, 38.0, 2.5)),
    Manoeuvre("loose", f"grip {LOOSE_GRIP}, arm 0 to 30 deg in 1.5 s", 0.0, 0.0, LOOSE_GRIP, 3.0, smooth(0.0, 30.0, 1.5)),
    Manoeuvre("open", "grip fully open, arm still", 0.0, 0.0, 0.0, 1.0, still(0.0)),
)
"""The four probes every calibration is checked against."""


def by_name(name: str) -> Manoeuvre:
    """The standard manoeuvre called ``name``."""
    return next(m for m in STANDARD if m.name == name)


def run(sim: Backend, manoeuvre: Manoeuvre, grip: float | None = None) -> tuple[State, list[State]]:
    """Reset ``sim`` to the manoeuvre's start and play it; the start state and one state per control step.

    ``grip`` overrides the manoeuvre's grip fraction (for a grip scan).
    """
    grip = manoeuvre.grip if grip is None else grip
    start = sim.reset(arm_angle=manoeuvre.arm_start, part_angle=manoeuvre.part_start, grip=1.0)
    states = []
    for k in range(round(manoeuvre.duration / sim.control_dt)):
        sim.command(manoeuvre.arm(k * sim.control_dt), grip)
        states.append(sim.step())
    return start, states
