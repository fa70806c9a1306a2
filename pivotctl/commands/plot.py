"""``pivotctl plot``: training runs (the paper's Fig. 2) or evaluations (its Figs. 3 and 4) on one figure."""

from __future__ import annotations

import json
import math
import reprlib
from pathlib import Path
from typing import Annotated

import typer

from pivotctl.commands.common import bad_input, check_creatable, console, fail

RESULT_RANGES = {"target": (-180.0, 180.0), "error_mean": (-180.0, 180.0), "error_std": (0.0, 360.0),
                 "drop_rate": (0.0, 1.0)}
"""What the numbers of an eval result's cell can be (errors are wrapped to +-180 deg); null stands for NaN."""


def plot(
    sources: Annotated[list[Path], typer.Argument(help="Run folders, or eval --out folders.", metavar="SOURCE...")],
    out: Annotated[Path | None, typer.Option(help="PNG file to write.")] = None,
    label: Annotated[list[str] | None, typer.Option(help="Legend label per source, in order (repeat).")] = None,
    part: Annotated[str, typer.Option(help="The part whose errors to compare (eval results only), or 'all' for "
                                            "a row per evaluation with a series per part (Fig. 4 each).")] = "1",
) -> None:
    """Compare training runs (as in the paper's figure 2) or evaluations (figure 3) on one plot.

    Run folders give the mean reward per episode against env steps (default out reward_curves.png);
    folders written by ``pivotctl eval --out`` give the final error against target, the success
    zone shaded, one series per evaluation and a panel per backend (default out error_vs_target.png).

    Examples:

    \b
        pivotctl plot runs/position-part1-seed0 runs/torque-part1-seed0 --out fig2.png
        pivotctl plot runs/a runs/b --label position --label torque
        pivotctl plot evals/position evals/torque --label position --label torque --out fig3.png
        pivotctl plot evals/paper evals/randomized --part all --out fig4_compared.png
    """
    from pivotctl import runs
    from pivotctl.plots import error_rows, error_vs_target, errors_by_part, errors_by_policy, reward_curves

    if label and len(label) != len(sources):
        fail(f"give one --label per source ({len(sources)}), got {len(label)}")
    evaluations = [(s / "results.json").is_file() for s in sources]
    if any(evaluations) and not all(evaluations):
        fail("give either run folders or eval results folders, not both")
    out = out or Path("error_vs_target.png" if all(evaluations) else "reward_curves.png")
    if out.suffix.lower() != ".png":
        fail(f"--out must name a .png file, got {out}")
    check_creatable("--out", out, folder=False, parents=False)
    with bad_input():
        try:
            if all(evaluations):
                reports = [read_results(s) for s in sources]
                labels = label or [str(s) for s in sources]
                if part == "all":
                    rows = {name: errors_by_part(report) for name, report in zip(labels, reports, strict=True)}
                    if not all(rows.values()):
                        fail("an evaluation to plot has no cells")
                    path = error_rows(rows, out, "Final error on each part")
                else:
                    panels = errors_by_policy(reports, labels, part)
                    if not panels:
                        fail(f"none of the evaluations covers part {part!r}")
                    path = error_vs_target(panels, out, f"Final error on part {part}")
            else:
                for run_dir in sources:
                    runs.read_run_file(run_dir)
                path = reward_curves(sources, out, labels=label)
        except OSError as exc:
            fail(f"cannot write {out}: {exc.strerror or exc}")
    console.print(f"wrote {path}")


def read_results(folder: Path) -> dict:
    """The report in an eval results folder, its cells checked to be plottable (missing values as NaN)."""
    try:
        report = json.loads((folder / "results.json").read_text())
        cells = report["cells"]
        if not isinstance(cells, list) or not all(isinstance(c, dict) for c in cells):
            raise ValueError("its cells are not a list of tables")
        for cell in cells:
            if not (isinstance(cell.get("backend"), str) and isinstance(cell.get("part"), str)):
                raise ValueError("a cell lacks its backend or part name")
            for key, (low, high) in RESULT_RANGES.items():
                value = cell.get(key, 0.0) if key == "drop_rate" else cell[key]
                number = isinstance(value, int | float) and not isinstance(value, bool)
                if key != "target" and (value is None or number and math.isnan(value)):
                    cell[key] = math.nan
                elif not (number and low <= value <= high):
                    raise ValueError(f"a cell's {key} is {reprlib.repr(value)}, not a number in [{low:g}, {high:g}]")
        return report
    except (OSError, ValueError, KeyError, TypeError, RecursionError) as exc:
        fail(f"{folder / 'results.json'} is not a readable eval result: {exc}")
