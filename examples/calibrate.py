"""Print the calibration probes of the gripper for every catalog part (figures quoted in docs/concepts/cell.md).

For each part: the four standard manoeuvres, then a scan of the grip on the loosened swing, which
shows the window between a grip that holds, one that lets the part turn, and one that drops it.

    python examples/calibrate.py [--backend mujoco] [--scene examples/part4.toml]
"""

from __future__ import annotations

import argparse

from rich.console import Console
from rich.table import Table

from pivotctl import backends, manoeuvres
from pivotctl.scene import load_scene

GRIPS = (0.19, 0.2, 0.21, 0.225, 0.25, 0.3, 0.4, 0.6, 1.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", default="mujoco", choices=backends.names())
    parser.add_argument("--scene", default=None, help="TOML file overriding the default cell")
    args = parser.parse_args()
    scene = load_scene(args.scene)
    console = Console()
    table = Table("part", "manoeuvre", "largest change of part angle, deg", "final part angle, deg",
                  "final arm angle, deg", "held throughout", "fingertip force at end, N",
                  title=f"standard manoeuvres ({args.backend})")
    scan = Table("part", *(f"grip {g}" for g in GRIPS), title="loosened swing: turn in deg (force N), or DROP")
    for part in scene.parts:
        sim = backends.make(args.backend, scene, part=part)
        for m in manoeuvres.STANDARD:
            start, states = manoeuvres.run(sim, m)
            change = max(abs(s.part_angle - start.part_angle) for s in states)
            table.add_row(part, f"{m.name}: {m.description}", f"{change:.3f}", f"{states[-1].part_angle:+.2f}",
                          f"{states[-1].arm_angle:+.2f}", str(all(s.held for s in states)), f"{sim.grip_force():.1f}")
        cells = []
        for grip in GRIPS:
            start, states = manoeuvres.run(sim, manoeuvres.by_name("loose"), grip=grip)
            turn = states[-1].part_angle - start.part_angle
            cells.append(f"{turn:+.1f} ({sim.grip_force():.1f})" if all(s.held for s in states) else "DROP")
        scan.add_row(part, *cells)
        sim.close()
    console.print(table)
    console.print(scan)


if __name__ == "__main__":
    main()
