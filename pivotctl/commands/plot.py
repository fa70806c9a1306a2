"""``pivotctl plot``: training runs (the paper's Fig. 2) or evaluations (its Figs. 3 and 4) on one figure."""

from __future__ import annotations

import fnmatch
import math
import os
import re
import reprlib
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Annotated

import typer

from pivotctl import caps
from pivotctl.commands.common import ERROR_FIGURE, RESULTS, bad_input, fail, say

RESULT_RANGES = {"target": (-180.0, 180.0), "error_mean": (-180.0, 180.0), "error_std": (0.0, 360.0),
                 "drop_rate": (0.0, 1.0), "success_rate": (0.0, 1.0)}
"""What the numbers of an eval result's cell can be (errors are wrapped to +-180 deg); null stands for NaN."""
WRITER = "pivotctl plot"
"""The software that the figures plot writes name (a PNG text field): plot replaces a file only if it names this."""
PLOT_FIGURES = "error_vs_target-*.png"
"""What :func:`figure_name` names: the figures plot draws in an eval folder (``eval --force`` replaces them too)."""


def plot(
    sources: Annotated[list[Path], typer.Argument(help="Run folders, or eval --out folders.", metavar="SOURCE")],
    out: Annotated[Path | None, typer.Option(help="PNG file to write (needed for several sources); one there is "
                                                  "replaced only if pivotctl plot wrote it, or with --force. "
                                                  "Default for one: reward_curves.png in a run folder; in an eval "
                                                  "folder error_vs_target-partN.png (or -all-parts), beside eval's own "
                                                  "error_vs_target.png, never over it.")] = None,
    label: Annotated[list[str] | None, typer.Option(help="Legend label per source, in order (repeat).",
                                                    metavar="<str>")] = None,
    part: Annotated[str, typer.Option(help="The part whose errors to compare (eval results only), or 'all' for "
                                            "a row per evaluation with a series per part (Fig. 4 each).")] = "1",
    force: Annotated[bool, typer.Option("--force", help="Replace --out even if pivotctl plot did not write it "
                                                        "(never eval's own error_vs_target.png).")] = False,
) -> None:
    """Compare training runs (paper's figure 2) or evaluations (figure 3).

    Run folders give the mean reward per episode and the periodic evaluation's success against env
    steps, on one plot; folders that pivotctl eval --out wrote give the final error against target,
    the success zone shaded, one series per evaluation and a panel per backend.

    Examples:

    \b
        pivotctl plot runs/position-part1-seed0
        pivotctl plot runs/a runs/b --label position --label torque --out a-b.png
        pivotctl plot evals/deploy
        pivotctl plot evals/position evals/torque --out fig3.png
        pivotctl plot evals/paper evals/randomized --part all --out fig4.png
    """
    for source in sources:
        if not source.exists():
            fail(f"{source} does not exist")
        if not source.is_dir():
            fail(f"{source} is not a folder: give a run folder or an eval --out folder")
    from pivotctl import runs

    if label and len(label) != len(sources):
        fail(f"give one --label per source ({len(sources)}), got {len(label)}")
    evaluations = [(s / RESULTS).is_file() for s in sources]
    if any(evaluations) and not all(evaluations):
        fail("give either run folders or eval results folders, not both")
    if out is None:
        if len(sources) > 1:
            fail("give --out FILE.png for a plot of several sources")
        out = sources[0] / (figure_name(part) if all(evaluations) else "reward_curves.png")
    if out.suffix.lower() != ".png":
        fail(f"--out must name a .png file, got {out}")
    _check_replaceable(out, force)
    with bad_input():
        if all(evaluations):
            draw = _error_figure([read_results(s) for s in sources], label or [str(s) for s in sources], part)
        else:
            for run_dir in sources:
                runs.read_run_file(run_dir)
            from pivotctl.plots import reward_curves  # matplotlib: once the sources are read

            draw = partial(reward_curves, sources, labels=label, made_by=WRITER)
        try:  # the figure is quick to draw: a file that cannot be written is refused when saving it
            path = draw(out)
        except OSError as exc:
            fail(f"cannot write {out}: {exc.strerror or exc}")
    say(f"wrote {path}")


def _check_replaceable(out: Path, force: bool) -> None:
    """Refuse an ``out`` that is there and that plot may not replace: anything but a regular file, eval's own
    figure beside its results, or (without ``force``) a file whose PNG text does not name :data:`WRITER`."""
    if not os.path.lexists(out):
        return
    if out.is_symlink() or not out.is_file():
        fail(f"--out {out} is there and is not a regular file; nothing is written over: choose another --out")
    if out.name == ERROR_FIGURE and (out.parent / RESULTS).is_file():
        fail(f"--out {out} is eval's own figure; plot writes beside it: choose another --out")
    if not force and written_by(out) != WRITER:
        fail(f"--out {out} is there and pivotctl plot did not write it; nothing is written over: choose another "
             "--out, or give --force")


def written_by(path: Path) -> str | None:
    """The software the PNG at ``path`` names (its ``Software`` text), or None for a file that is no PNG or names
    none. Only the header and the chunks before the image data are read."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path, formats=["PNG"]) as image:
            software = image.info.get("Software")
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError):
        return None
    return software if isinstance(software, str) else None


def is_plot_figure(path: Path) -> bool:
    """Whether ``path`` is a figure plot drew in an eval folder: named as :func:`figure_name` names them, a
    regular file, and naming :data:`WRITER` as its software (``eval --force`` removes these, and only these)."""
    return (fnmatch.fnmatchcase(path.name, PLOT_FIGURES) and not path.is_symlink() and path.is_file()
            and written_by(path) == WRITER)


def figure_name(part: str) -> str:
    """The figure plot draws in one eval folder by default, for ``--part`` ``part``: named for what it shows,
    and never eval's own ``error_vs_target.png`` (every part), which it would silently replace."""
    shown = "all-parts" if part == "all" else "part" + re.sub(r"[^\w.-]", "_", part)  # a --part in no scene
    return PLOT_FIGURES.replace("*", shown)


def _error_figure(reports: list[dict], labels: list[str], part: str) -> Callable[[Path], Path]:
    """What draws the final errors of ``reports`` on ``part`` (Fig. 3), or with ``all`` a row per report (Fig. 4)."""
    from pivotctl.plots import error_rows, error_vs_target, errors_by_part, errors_by_policy

    if part == "all":
        rows = {name: errors_by_part(report) for name, report in zip(labels, reports, strict=True)}
        if not all(rows.values()):
            fail("an evaluation to plot has no cells")
        return partial(error_rows, rows, title="Final error on each part", made_by=WRITER)
    panels = errors_by_policy(reports, labels, part)
    if not panels:
        fail(f"none of the evaluations covers part {part!r}")
    return partial(error_vs_target, panels, title=f"Final error on part {part}", made_by=WRITER)


def read_results(folder: Path) -> dict:
    """The report in an eval results folder, its cells checked to be plottable (missing values as NaN)."""
    from pivotctl import files
    from pivotctl.errors import InputError

    try:
        report = files.read_json(folder / RESULTS, caps.RESULTS_BYTES_MAX, "eval result", InputError)
        if not isinstance(report, dict) or "cells" not in report:
            raise ValueError("it is not a table of cells")
        cells = report["cells"]
        if not isinstance(cells, list) or not all(isinstance(c, dict) for c in cells):
            raise ValueError("its cells are not a list of tables")
        for cell in cells:
            if not (isinstance(cell.get("backend"), str) and isinstance(cell.get("part"), str)):
                raise ValueError("a cell lacks its backend or part name")
            runs = cell.get("runs")
            if not (isinstance(runs, int) and not isinstance(runs, bool) and 1 <= runs <= caps.RUNS_PER_CELL_MAX):
                raise ValueError(f"a cell's runs is {reprlib.repr(runs)}, not a whole number in "
                                 f"[1, {caps.RUNS_PER_CELL_MAX:,}]")
            for key, (low, high) in RESULT_RANGES.items():
                value = cell.get(key, 0.0) if key == "drop_rate" else cell[key]
                number = isinstance(value, int | float) and not isinstance(value, bool)
                if key != "target" and (value is None or number and math.isnan(value)):
                    cell[key] = math.nan
                elif not (number and low <= value <= high):
                    raise ValueError(f"a cell's {key} is {reprlib.repr(value)}, not a number in [{low:g}, {high:g}]")
        return report
    except InputError as exc:  # not a regular file, past its cap, not JSON: the reader's own line
        fail(str(exc))
    except (OSError, ValueError, KeyError, TypeError, RecursionError) as exc:
        fail(f"{folder / RESULTS} is not a readable eval result: {exc}")
