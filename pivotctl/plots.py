"""Figures: the paper's Fig. 2 (mean reward per episode during training) for one or more runs, and
Figs. 3 and 4 (final error against target, the success zone shaded) for evaluation sweeps."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pivotctl import rules, runs  # noqa: E402


def episode_returns(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """Env step at the end of each training episode, and the episode's return."""
    path = Path(run_dir) / runs.EPISODES
    if not path.is_file():
        raise runs.RunError(f"{run_dir} has no episode log ({runs.EPISODES})")
    try:
        with path.open() as f:
            rows = list(csv.DictReader(f))
        return np.array([int(r["step"]) for r in rows]), np.array([float(r["return"]) for r in rows])
    except (OSError, csv.Error, KeyError, TypeError, ValueError) as exc:  # ValueError: also undecodable text
        raise runs.RunError(f"{path} is not a readable episode log: {exc}") from None


def rolling_mean(values: np.ndarray, window: int = 100) -> np.ndarray:
    """Mean of each value with the up to ``window - 1`` values before it (as SB3's ep_rew_mean)."""
    sums = np.cumsum(np.insert(values, 0, 0.0))
    counts = np.minimum(np.arange(1, len(values) + 1), window)
    return (sums[1:] - sums[np.arange(1, len(values) + 1) - counts]) / counts


def reward_curves(run_dirs: Sequence[Path], out: Path, labels: Sequence[str] | None = None) -> Path:
    """Plot mean episode return against env steps for each run on one figure; write a PNG to ``out``."""
    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    for i, run_dir in enumerate(run_dirs):
        steps, returns = episode_returns(run_dir)
        x, y = steps, rolling_mean(returns)
        if labels:
            label = labels[i]
        else:
            run = runs.read_run_file(run_dir)
            label = f"{Path(run_dir).name} ({run['env']['actuator']}, part {run['env']['part']})"
        ax.plot(x, y, label=label)
    ax.set_xlabel("env steps")
    ax.set_ylabel("mean reward per episode (last 100 episodes)")
    ax.set_title("Training: mean reward per episode (paper Fig. 2)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out)
    plt.close(fig)
    return out

ERROR_FIGURE = "error_vs_target.png"
"""The figure ``pivotctl eval --out`` writes beside its results."""


def error_vs_target(panels: Mapping[str, Mapping[str, Sequence[Mapping]]], out: Path, title: str) -> Path:
    """Final error (mean and standard deviation over the runs) against target, the success zone shaded.

    ``panels`` maps each panel's title (a backend) to its series: a legend label and the sweep cells
    to draw (``pivotctl eval`` results, with ``target``, ``error_mean`` and ``error_std``). Several
    policies in a panel make the paper's Fig. 3, several parts its Fig. 4. Writes a PNG to ``out``.
    """
    return error_rows({"": panels}, out, title)


def error_rows(rows: Mapping[str, Mapping[str, Mapping[str, Sequence[Mapping]]]], out: Path, title: str) -> Path:
    """:func:`error_vs_target` with a row of panels per entry of ``rows`` (say a policy's Fig. 4 each),
    the row's name before each panel's title; all panels share the error axis, for comparison."""
    width = max(len(panels) for panels in rows.values())
    fig, axes = plt.subplots(len(rows), width, figsize=(6 * width, 4.2 * len(rows)), dpi=120, sharey=True,
                             squeeze=False)
    for row_axes, (row, panels) in zip(axes, rows.items(), strict=True):
        for ax, (name, series) in zip(row_axes, panels.items(), strict=False):
            _error_panel(ax, series)
            ax.set_title(f"{row}: {name}" if row else name)
        for ax in row_axes[len(panels):]:
            ax.set_visible(False)
        row_axes[0].set_ylabel("final error theta_part - theta_tgt (deg)")
    fig.suptitle(title)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out)
    plt.close(fig)
    return out


def error_grid(panels: Mapping[str, Mapping[str, Sequence[Mapping]]], out: Path, title: str, columns: int = 2) -> Path:
    """:func:`error_vs_target` with its panels in a grid ``columns`` wide, filled row by row (say a panel
    per cell and simulator); all panels share the error axis, for comparison. Writes a PNG to ``out``."""
    if not panels or columns < 1:
        raise ValueError(f"a grid needs panels and at least one column, got {len(panels)} and {columns}")
    columns = min(columns, len(panels))
    rows = -(-len(panels) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(6 * columns, 4.2 * rows), dpi=120, sharey=True, squeeze=False,
                             layout="constrained")
    for ax, (name, series) in zip(axes.flat, panels.items(), strict=False):
        _error_panel(ax, series)
        ax.set_title(name)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for row_axes in axes:
        row_axes[0].set_ylabel("final error theta_part - theta_tgt (deg)")
    fig.suptitle(title)
    out = Path(out)
    fig.savefig(out)
    plt.close(fig)
    return out


def _error_panel(ax: plt.Axes, series: Mapping[str, Sequence[Mapping]]) -> None:
    targets = [c["target"] for cells in series.values() for c in cells]
    grid = np.linspace(min(targets), max(targets), 400)
    band = np.array([rules.success_band(t) for t in grid])
    ax.fill_between(grid, -band, band, color="tab:green", alpha=0.3, lw=0, label="success zone")
    for label, cells in series.items():
        cells = sorted(cells, key=lambda c: c["target"])
        ax.errorbar([c["target"] for c in cells], [c["error_mean"] for c in cells],
                    yerr=[c["error_std"] for c in cells], marker="o", ms=4, capsize=3, label=label)
    # The final error of a dropped part is its angle as it left the grasp: mark the cells that had drops.
    dropped = [c for cells in series.values() for c in cells if c.get("drop_rate", 0) > 0]
    if dropped:
        ax.scatter([c["target"] for c in dropped], [c["error_mean"] for c in dropped], s=80, marker="x",
                   color="tab:red", zorder=3, label="runs with drops")
    ax.axhline(0.0, color="0.4", lw=0.6)
    ax.set_xlabel("target angle (deg)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")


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
