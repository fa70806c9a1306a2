"""Parity between two simulator backends: the standard manoeuvres played on both, compared.

A policy trained in one simulator is only evaluated meaningfully in another if the two cells behave
alike where it matters: the same grip holds, turns or drops the part. This module plays each
standard probe (:data:`pivotctl.manoeuvres.STANDARD`) on both backends and reports how far the part's
angle trajectories differ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pivotctl import backends, manoeuvres
from pivotctl.manoeuvres import Manoeuvre
from pivotctl.scene import Scene

DEFAULT_BACKENDS = ("mujoco", "pybullet")


@dataclass(frozen=True)
class ManoeuvreParity:
    """One manoeuvre on both backends. Angles in degrees; differences are second backend minus first."""

    manoeuvre: str
    description: str
    rms_difference: float | None
    """RMS difference of the part angle over the control steps in which both backends still held the part
    (after a drop the angle is that of a falling or landed part, which no model is meant to agree on);
    None if either dropped it at once."""
    compared_steps: int
    """Control steps in the RMS: the steps before the first drop in either backend."""
    final_difference: float
    """Difference of the part angle at the manoeuvre's end."""
    final_angle: dict[str, float]
    """Part angle at the manoeuvre's end, per backend."""
    turn: dict[str, float]
    """Final minus start part angle, per backend."""
    held: dict[str, bool]
    """Whether each backend held the part throughout."""


@dataclass(frozen=True)
class ParityReport:
    """The standard manoeuvres compared between two backends for one part."""

    part: str
    backends: tuple[str, str]
    manoeuvres: list[ManoeuvreParity]


def compare_manoeuvre(sims: dict[str, backends.Backend], manoeuvre: Manoeuvre) -> ManoeuvreParity:
    """Play ``manoeuvre`` on each of the two backends in ``sims`` and compare the part angles."""
    runs = {name: manoeuvres.run(sim, manoeuvre) for name, sim in sims.items()}
    (first, (start_a, a)), (second, (start_b, b)) = runs.items()
    compared = next((k for k, (x, y) in enumerate(zip(a, b, strict=True)) if not (x.held and y.held)), len(a))
    diffs = [y.part_angle - x.part_angle for x, y in zip(a[:compared], b[:compared], strict=True)]
    rms = math.sqrt(sum(d * d for d in diffs) / compared) if compared else None
    return ManoeuvreParity(
        manoeuvre=manoeuvre.name,
        description=manoeuvre.description,
        rms_difference=rms,
        compared_steps=compared,
        final_difference=b[-1].part_angle - a[-1].part_angle,
        final_angle={first: a[-1].part_angle, second: b[-1].part_angle},
        turn={first: a[-1].part_angle - start_a.part_angle, second: b[-1].part_angle - start_b.part_angle},
        held={first: all(s.held for s in a), second: all(s.held for s in b)},
    )


def compare(scene: Scene, part: str = "1", pair: tuple[str, str] = DEFAULT_BACKENDS,
            probes: tuple[Manoeuvre, ...] = manoeuvres.STANDARD) -> ParityReport:
    """Play ``probes`` with ``part`` on both backends of ``pair`` and compare them.

    Raises :class:`pivotctl.scene.SceneError` for an unknown part and
    :class:`backends.UnknownBackendError` for an unknown backend.
    """
    scene.part(part)
    if len(set(pair)) != 2:
        raise ValueError(f"compare two different backends, got {pair}")
    sims = {name: backends.make(name, scene, part=str(part)) for name in pair}
    try:
        results = [compare_manoeuvre(sims, m) for m in probes]
    finally:
        for sim in sims.values():
            sim.close()
    return ParityReport(part=str(part), backends=pair, manoeuvres=results)
