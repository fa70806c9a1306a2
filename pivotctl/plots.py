"""Figures: the paper's Fig. 2 (mean reward per episode during training, and the periodic
evaluation's success) for one or more runs, and Figs. 3 and 4 (final error against target, the
success zone shaded) for evaluation sweeps."""

from __future__ import annotations

import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import PercentFormatter  # noqa: E402

from pivotctl import rules, runs  # noqa: E402
from pivotctl.scene import scene_from_dict  # noqa: E402

ZONE_COLOUR = "tab:green"
"""The success zone's shading."""
DROP_COLOUR = "tab:red"
"""The marker of cells that had drops."""
MADE_BY = "pivotctl"
"""The software a figure names, unless its writer says more (``pivotctl plot``)."""
PANEL_SIZE = (8.5, 4.2)
"""Width and height of an error-against-target panel, in: the axes and, right of them, their legend."""
LEGEND_CHARS = 40
"""Longest line of a legend entry beside a panel, characters: a longer label wraps, leaving the axes their width."""
SERIES_COLOURS = tuple(f"tab:{name}" for name in ("blue", "orange", "purple", "brown", "pink", "gray", "olive", "cyan"))
"""Colours of the error series in turn: matplotlib's tab10 without the zone's and the drop marker's,
so that no series reads as the zone or as drops."""


def _log_columns(path: Path, columns: Sequence[str], what: str) -> list[np.ndarray]:
    """The named columns of a run's CSV log as float arrays; :class:`runs.RunError` if it cannot be read."""
    header, *rows = runs.log_rows(path)
    missing = [c for c in columns if c not in header]
    if missing:
        raise runs.RunError(f"{path} is not a readable {what}: it has no column {', '.join(missing)}")
    try:
        return [np.array([float(r[header.index(c)]) for r in rows]) for c in columns]
    except ValueError as exc:  # an empty field, where a value is undefined
        raise runs.RunError(f"{path} is not a readable {what}: {exc}") from None


def episode_returns(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """Env step at the end of each training episode, and the episode's return."""
    path = Path(run_dir) / runs.EPISODES
    if not path.is_file():
        raise runs.RunError(f"{run_dir} has no episode log ({runs.EPISODES})")
    steps, returns = _log_columns(path, ("step", "return"), "episode log")
    return steps.astype(int), returns


def evaluation_success(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """Env step of each periodic evaluation, and its success rate; empty for a run not evaluated yet."""
    path = Path(run_dir) / runs.EVALUATIONS
    if not path.is_file():
        return np.array([], dtype=int), np.array([])
    steps, success = _log_columns(path, ("step", "success_rate"), "evaluation log")
    return steps.astype(int), success


def rolling_mean(values: np.ndarray, window: int = 100) -> np.ndarray:
    """Mean of each value with the up to ``window - 1`` values before it (as SB3's ep_rew_mean)."""
    sums = np.cumsum(np.insert(values, 0, 0.0))
    counts = np.minimum(np.arange(1, len(values) + 1), window)
    return (sums[1:] - sums[np.arange(1, len(values) + 1) - counts]) / counts


def run_label(run_dir: Path) -> str:
    """A run's legend label from its run file: folder name, actuator and part, and what else shapes the run.

    The parts of the periodic evaluation when they are not just the training part, the training
    backends when there are several, "randomized" when the scene randomizes the cell, and the ruckig
    setpoint smoothing when set: two runs on the same part can differ in any of these.
    """
    run = runs.read_run_file(run_dir)
    env, config = run["env"], run.get("config", {})
    details = [env["actuator"], f"part {env['part']}"]
    eval_parts = list(config.get("eval_parts") or [env["part"]])
    if eval_parts != [env["part"]]:
        details.append(f"eval on part{'s' if len(eval_parts) > 1 else ''} {', '.join(eval_parts)}")
    backends = config.get("train_backends") or []
    if len(backends) > 1:
        details.append("+".join(backends))
    if scene_from_dict(env["scene"], f"{run_dir}: scene").randomize.active:
        details.append("randomized")
    if env.get("smoothing") is not None:
        details.append("ruckig smoothing")
    return f"{Path(run_dir).name} ({', '.join(details)})"


def reward_curves(run_dirs: Sequence[Path], out: Path, labels: Sequence[str] | None = None,
                  made_by: str = MADE_BY) -> Path:
    """Plot each run's mean episode return, and below it its periodic evaluation's success rate, against
    env steps (one colour per run); write a PNG to ``out``. Labels default to :func:`run_label`."""
    fig, (reward_ax, success_ax) = plt.subplots(2, 1, figsize=(8, 6.5), dpi=120, sharex=True, layout="constrained",
                                                gridspec_kw={"height_ratios": (3, 2)})
    for i, run_dir in enumerate(run_dirs):
        steps, returns = episode_returns(run_dir)
        (line,) = reward_ax.plot(steps, rolling_mean(returns), label=labels[i] if labels else run_label(run_dir))
        eval_steps, success = evaluation_success(run_dir)
        if len(eval_steps):
            success_ax.plot(eval_steps, success, marker="o", ms=3, color=line.get_color())
    reward_ax.set_ylabel("mean reward per episode\n(last 100 episodes)")
    reward_ax.set_title("Training: mean reward per episode (paper Fig. 2) and evaluation success")
    success_ax.set_ylabel("periodic evaluation\nsuccess rate")
    success_ax.set_ylim(-0.03, 1.03)
    success_ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    success_ax.set_xlabel("env steps")
    for ax in (reward_ax, success_ax):
        ax.grid(alpha=0.3)
    fig.legend(loc="outside lower center", fontsize="small")  # below the panels: run labels can be long
    return _save(fig, out, made_by)


def error_vs_target(panels: Mapping[str, Mapping[str, Sequence[Mapping]]], out: Path, title: str,
                    made_by: str = MADE_BY) -> Path:
    """Final error (mean and standard deviation over the runs) against target, the success zone shaded.

    ``panels`` maps each panel's title (a backend) to its series: a legend label and the sweep cells
    to draw (``pivotctl eval`` results, with ``target``, ``runs``, ``success_rate``, ``error_mean``
    and ``error_std``; cells with a ``drop_rate`` are marked). The legend gives each series' runs per
    cell and success rate (:func:`series_label`). Several policies in a panel make the paper's
    Fig. 3, several parts its Fig. 4. Writes a PNG to ``out``.
    """
    return error_rows({"": panels}, out, title, made_by)


def error_rows(rows: Mapping[str, Mapping[str, Mapping[str, Sequence[Mapping]]]], out: Path, title: str,
               made_by: str = MADE_BY) -> Path:
    """:func:`error_vs_target` with a row of panels per entry of ``rows`` (say a policy's Fig. 4 each),
    the row's name before each panel's title; all panels share the error axis, for comparison."""
    width = max(len(panels) for panels in rows.values())
    fig, axes = plt.subplots(len(rows), width, figsize=(PANEL_SIZE[0] * width, PANEL_SIZE[1] * len(rows)), dpi=120,
                             sharey=True, squeeze=False, layout="constrained")
    for row_axes, (row, panels) in zip(axes, rows.items(), strict=True):
        for ax, (name, series) in zip(row_axes, panels.items(), strict=False):
            _error_panel(ax, series)
            ax.set_title(f"{row}: {name}" if row else name)
        for ax in row_axes[len(panels):]:
            ax.set_visible(False)
        row_axes[0].set_ylabel("final error theta_part - theta_tgt (deg)")
    fig.suptitle(title)
    return _save(fig, out, made_by)


def error_grid(panels: Mapping[str, Mapping[str, Sequence[Mapping]]], out: Path, title: str, columns: int = 2,
               made_by: str = MADE_BY) -> Path:
    """:func:`error_vs_target` with its panels in a grid ``columns`` wide, filled row by row (say a panel
    per cell and simulator); all panels share the error axis, for comparison. Writes a PNG to ``out``."""
    if not panels or columns < 1:
        raise ValueError(f"a grid needs panels and at least one column, got {len(panels)} and {columns}")
    columns = min(columns, len(panels))
    rows = -(-len(panels) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(PANEL_SIZE[0] * columns, PANEL_SIZE[1] * rows), dpi=120,
                             sharey=True, squeeze=False, layout="constrained")
    for ax, (name, series) in zip(axes.flat, panels.items(), strict=False):
        _error_panel(ax, series)
        ax.set_title(name)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for row_axes in axes:
        row_axes[0].set_ylabel("final error theta_part - theta_tgt (deg)")
    fig.suptitle(title)
    return _save(fig, out, made_by)


def _save(fig: plt.Figure, out: Path, made_by: str) -> Path:
    """Write ``fig`` to the PNG ``out``, naming ``made_by`` as its software (what ``pivotctl plot`` reads to tell
    a figure it wrote from one it did not), and close it."""
    out = Path(out)
    fig.savefig(out, metadata={"Software": made_by})
    plt.close(fig)
    return out


def series_label(label: str, cells: Sequence[Mapping], width: int | None = None) -> str:
    """``label`` with the series' runs per cell and its success rate over all its runs (cells weighted by runs).

    With ``width``, a label that would run past ``width`` characters is wrapped at its spaces (a path
    stays whole), the runs and success on a line of their own.
    """
    counts = sorted({int(c["runs"]) for c in cells})
    per_cell = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
    total = sum(c["runs"] for c in cells)
    success = sum(c["runs"] * c["success_rate"] for c in cells) / total if total else float("nan")
    stats = f"({per_cell} runs/cell, {_percent(success)} success)"
    if width is None or len(label) + 1 + len(stats) <= width:
        return f"{label} {stats}"
    return f"{textwrap.fill(label, width, break_long_words=False, break_on_hyphens=False)}\n{stats}"


def _percent(rate: float) -> str:
    """``rate`` as a whole percentage that never rounds a partial success to 0% or 100%."""
    if 0 < rate < 0.005:
        return "<1%"
    if 0.995 <= rate < 1:
        return ">99%"
    return f"{rate:.0%}"


def _error_panel(ax: plt.Axes, series: Mapping[str, Sequence[Mapping]]) -> None:
    targets = [c["target"] for cells in series.values() for c in cells]
    grid = np.linspace(min(targets), max(targets), 400)
    band = np.array([rules.success_band(t) for t in grid])
    ax.fill_between(grid, -band, band, color=ZONE_COLOUR, alpha=0.3, lw=0, label="success zone")
    for i, (label, cells) in enumerate(series.items()):
        cells = sorted(cells, key=lambda c: c["target"])
        ax.errorbar([c["target"] for c in cells], [c["error_mean"] for c in cells],
                    yerr=[c["error_std"] for c in cells], marker="o", ms=4, capsize=3,
                    color=SERIES_COLOURS[i % len(SERIES_COLOURS)], label=series_label(label, cells, LEGEND_CHARS))
    # The final error of a dropped part is its angle as it left the grasp: mark the cells that had drops.
    dropped = [c for cells in series.values() for c in cells if c.get("drop_rate", 0) > 0]
    if dropped:
        ax.scatter([c["target"] for c in dropped], [c["error_mean"] for c in dropped], s=80, marker="x",
                   color=DROP_COLOUR, zorder=3, label="runs with drops")
    ax.axhline(0.0, color="0.4", lw=0.6)
    ax.set_xlabel("target angle (deg)")
    ax.grid(alpha=0.3)
    # Right of the axes, where it covers no data point; the constrained layout makes room for it.
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)


def errors_by_part(report: Mapping) -> dict[str, dict[str, list[Mapping]]]:
    """The panels of Fig. 4 for one sweep report: a panel per backend, a series per part."""
    panels: dict[str, dict[str, list[Mapping]]] = {}
    for cell in report["cells"]:
        panels.setdefault(cell["backend"], {}).setdefault(f"part {cell['part']}", []).append(cell)
    return panels


def errors_by_policy(reports: Sequence[Mapping], labels: Sequence[str], part: str) -> dict[str, dict[str, list[Mapping]]]:
    """The panels of Fig. 3 for several sweep reports: a panel per backend, a series per report, on ``part``."""
    panels: dict[str, dict[str, list[Mapping]]] = {}
    for report, label in zip(reports, labels, strict=True):
        for cell in report["cells"]:
            if cell["part"] == part:
                panels.setdefault(cell["backend"], {}).setdefault(label, []).append(cell)
    return panels


def pooled_over_parts(cells: Sequence[Mapping]) -> list[dict]:
    """Sweep cells (``pivotctl eval`` results) of several parts pooled into one per backend and target.

    Each pooled cell holds all the runs of the cells it pools: ``runs``, the run-weighted
    ``success_rate`` and ``drop_rate``, and the mean and (population) standard deviation of the final
    error over those runs, exactly as if it had been one cell, from each cell's own mean and std.
    Pooled cells keep the order of their first cell; ``parts`` names the parts pooled.
    """
    groups: dict[tuple[str, float], list[Mapping]] = {}
    for cell in cells:
        groups.setdefault((cell["backend"], cell["target"]), []).append(cell)
    pooled = []
    for (backend, target), group in groups.items():
        n = np.array([c["runs"] for c in group], dtype=float)
        mean = np.array([c["error_mean"] for c in group])
        std = np.array([c["error_std"] for c in group])
        total = n.sum()
        pooled_mean = float(np.dot(n, mean) / total)
        second_moment = float(np.dot(n, std**2 + mean**2) / total)
        pooled.append({"backend": backend, "target": target, "parts": [c["part"] for c in group], "runs": int(total),
                       "success_rate": float(np.dot(n, [c["success_rate"] for c in group]) / total),
                       "drop_rate": float(np.dot(n, [c["drop_rate"] for c in group]) / total),
                       "error_mean": pooled_mean, "error_std": float(np.sqrt(max(second_moment - pooled_mean**2, 0.0)))})
    return pooled
