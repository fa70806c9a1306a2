"""One training recipe over several seeds: a run folder each, trained one after another or as Ray tasks.

A recipe is judged over seeds, not by one lucky run: the summary gives each seed's best and last
periodic evaluation and their mean and spread.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from statistics import fmean, pstdev
from typing import TYPE_CHECKING

from pivotctl.presets import TrainConfig
from pivotctl.runs import EnvSpec

if TYPE_CHECKING:
    from rich.console import Console

    from pivotctl.train import TrainResult


@dataclass(frozen=True)
class SeedRun:
    """One seed's training run: everything :func:`pivotctl.train.train` needs, in a form Ray can ship."""

    spec: EnvSpec
    preset: str
    config: TrainConfig
    seed: int
    run_dir: Path
    command: tuple[str, ...]
    """The command line recorded in the run file: the one that trains this seed alone."""
    stop_at_success: float | None = None


def train_seed(job: SeedRun, console: Console | None = None) -> TrainResult:
    """Train ``job``'s run (quietly unless given a ``console``: a Ray task's output goes nowhere)."""
    from rich.console import Console

    from pivotctl.train import train

    return train(job.spec, job.preset, job.config, job.seed, job.run_dir, console=console or Console(quiet=True),
                 command=list(job.command), stop_at_success=job.stop_at_success)


def summary(jobs: Sequence[SeedRun], results: Sequence[TrainResult]) -> dict:
    """Per seed its run folder, status, steps, best and last evaluation success; their mean and spread."""
    rows = [{"seed": job.seed, "run_dir": str(job.run_dir), "status": r.status, "steps": r.steps_done,
             "best_success_rate": r.best_success_rate,
             "last_success_rate": r.latest_eval["success_rate"] if r.latest_eval else None,
             "wall_time": r.wall_time} for job, r in zip(jobs, results, strict=True)]
    report: dict = {"seeds": rows}
    for key in ("best_success_rate", "last_success_rate"):
        values = [row[key] for row in rows if row[key] is not None]
        report[key] = {"mean": fmean(values), "std": pstdev(values)} if values else None
    return report
