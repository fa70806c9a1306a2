"""The scripted controller's name and its tunings, as plain data.

They are kept apart from the controller itself (:mod:`pivotctl.scripted`, which loads numpy and the policy
interface), so that the command line names the controller and the training presets name a teacher's tuning
without loading either; the controller takes them from here.
"""

from __future__ import annotations

from dataclasses import dataclass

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
    tilt_from: float | None = None
    """From this target magnitude on (deg), tilt the arm with the grip closed first, then release at
    ``release_margin``; None: never."""
    release_margin: float = 3.0
    """The loose grip's margin after a tilt."""
    clamp_lead: float | None = None
    """Clamp once the error predicted this far ahead (s) from the part's speed is in the clamping zone,
    or the part crossed the target between two steps; None: once the error itself is in it."""


JUMPING = Tuning(margin=5.0, integral=0.2, fine_margin=2.0)
"""Setpoints as the policy gives them, whose steps swing the part hard. The loose grip stays several times
above the force at which the part slides out, since a grip near it lets the heavier parts slide out at the
far targets. The push grows fast (0.2 deg per degree of error each step), which a learned policy imitates
far better than a slow one while the controller still pivots every part. Within 2 deg of the target the grip
loosens further (margin 2): a grip that stays tight there leaves a part just off the target stuck until the
arm has tilted far, a slow ramp that cloned policies do not reproduce."""
SMOOTHED = Tuning(margin=2.0, integral=0.02, fine_margin=2.0)
"""Ruckig-smoothed setpoints, which turn the part gently: a tighter loose grip leaves friction that stops the
heaviest part short of the far targets, where the arm is at its joint limit, and a fast-growing push
overshoots and drops parts."""
TILTED = Tuning(margin=2.5, integral=0.04, fine_margin=2.5, tilt_from=25.0, release_margin=3.0, clamp_lead=0.03)
"""Ruckig-smoothed setpoints, and a grip that holds below the friction it believes. The margins of
:data:`SMOOTHED`, set for the true friction, drop the light parts on a cell whose friction is lower than the
controller believes; a margin of 2.5 holds them, and a push growing twice as fast keeps the pivot as quick
as SMOOTHED's. At the far targets (from 25 deg) the arm is at or near its joint limit: the part can only turn
the last degrees towards hanging by gravity, against the torsional friction of a grip that must also hold
it, and stops short. Tilted with the grip closed and then released, the part falls with momentum instead,
and is clamped as it passes (30 ms ahead of its speed, since the fingers take some time to close)."""
TUNINGS = {"jumping": JUMPING, "smoothed": SMOOTHED, "tilted": TILTED}
"""The tunings by name (a training preset's ``demo_tuning``)."""
