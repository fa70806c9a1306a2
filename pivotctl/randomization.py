"""Domain randomization: a variant of the cell drawn from the scene's ``[randomize]`` ranges."""

from __future__ import annotations

import dataclasses

import numpy as np

from pivotctl.scene import Scene


def draw(scene: Scene, part: str, rng: np.random.Generator) -> Scene:
    """``scene`` with its part ``part``, friction and gains scaled by factors drawn uniformly from its ranges."""
    r = scene.randomize

    def factor(bounds: tuple[float, float]) -> float:
        return float(rng.uniform(*bounds))

    nominal = scene.part(part)
    drawn = dataclasses.replace(nominal, mass=nominal.mass * factor(r.part_mass),
                                length=nominal.length * factor(r.part_length), width=nominal.width * factor(r.part_width))
    return dataclasses.replace(
        scene, parts=scene.parts | {part: drawn},
        contact=dataclasses.replace(scene.contact, sliding=scene.contact.sliding * factor(r.sliding),
                                    torsional=scene.contact.torsional * factor(r.torsional)),
        arm=dataclasses.replace(scene.arm, kp=scene.arm.kp * factor(r.arm_kp)),
        gripper=dataclasses.replace(scene.gripper, kp=scene.gripper.kp * factor(r.gripper_kp)),
    )
