"""``pivotctl parity``: the standard grip manoeuvres on MuJoCo and PyBullet, the part's angle compared."""

from __future__ import annotations

import dataclasses
from typing import Annotated

import typer

from pivotctl import jsonout
from pivotctl.commands.common import JsonOption, SceneOption, bad_input, console, say


def parity(
    part: Annotated[str, typer.Option(help="Catalog part held (1, 2, 3 or one from --scene).")] = "1",
    scene: SceneOption = None,
    as_json: JsonOption = False,
) -> None:
    """Compare MuJoCo and PyBullet on the standard grip manoeuvres.

    Per manoeuvre (hold, swing, loose, open): the RMS difference of the part-angle trajectories while
    both simulators hold the part, the difference of the final angles, and whether each held it.

    Examples:

    \b
        pivotctl parity
        pivotctl parity --part 3 --json
    """
    from pivotctl.parity import compare
    from pivotctl.scene import load_scene

    with bad_input():
        report = compare(load_scene(scene), part)
    if as_json:
        typer.echo(jsonout.dumps(dataclasses.asdict(report)))
        return
    from rich.table import Table

    first, second = report.backends
    table = Table("manoeuvre", "RMS diff", "steps", f"final, {first} / {second}", "final diff",
                  f"held, {first} / {second}", title=f"part {report.part}: {second} against {first}, angles in deg")
    for m in report.manoeuvres:
        rms = "-" if m.rms_difference is None else f"{m.rms_difference:.3f}"
        held = " / ".join("yes" if m.held[name] else "no" for name in (first, second))
        table.add_row(m.manoeuvre, rms, str(m.compared_steps), f"{m.final_angle[first]:+.2f} / {m.final_angle[second]:+.2f}",
                      f"{m.final_difference:+.2f}", held)
    console().print(table)
    say("RMS over the steps in which both held the part; after a drop the part falls or lies on the floor.")
