"""Wall time and env steps until PPO's periodic evaluation first reaches 90% and 95% success.

Runs ``pivotctl train`` from scratch (the scratch preset unless told) on part 1, for position and torque
actuation, stopping once an evaluation reaches 95%. Each evaluation runs every fixed target (nine
across -40..40 deg) ``--eval-runs`` times; wall time includes the evaluations. The paper's budget,
for comparison: 4M env steps.

    python benchmarks/train_to_success.py [--actuator position torque] [--budget-steps 6000000] [--out runs/bench]
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import subprocess
import tempfile
from pathlib import Path

from pivotctl import runs

PAPER_BUDGET = 4_000_000


def first_reaching(run_dir: Path, level: float) -> dict | None:
    """The first evaluation row of ``run_dir`` at or above ``level`` success."""
    with (run_dir / runs.EVALUATIONS).open() as f:
        return next((row for row in csv.DictReader(f) if float(row["success_rate"]) >= level), None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--actuator", nargs="+", default=["position", "torque"])
    parser.add_argument("--preset", default="scratch")
    parser.add_argument("--budget-steps", type=int, default=6_000_000, help="give up after this many env steps")
    parser.add_argument("--eval-runs", type=int, default=10, help="episodes per target in each evaluation")
    parser.add_argument("--eval-every", type=int, default=100_000, help="env steps between evaluations")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="keep the runs here (a temporary folder otherwise)")
    args = parser.parse_args()
    print(f"machine: {platform.machine()} {platform.processor() or ''} python {platform.python_version()}; "
          f"preset {args.preset}, seed {args.seed}, {args.eval_runs} runs per target, eval every {args.eval_every:,}")
    out = args.out or Path(tempfile.mkdtemp(prefix="pivotctl-bench-"))
    for actuator in args.actuator:
        run_dir = out / f"{actuator}-seed{args.seed}"
        command = ["pivotctl", "train", "--preset", args.preset, "--actuator", actuator, "--seed", str(args.seed),
                   "--steps", str(args.budget_steps), "--eval-runs", str(args.eval_runs), "--eval-every",
                   str(args.eval_every), "--stop-at-success", "0.95", "--out", str(run_dir), "--json"]
        report = json.loads(subprocess.run(command, check=True, capture_output=True, text=True).stdout)
        for level in (0.90, 0.95):
            row = first_reaching(run_dir, level)
            if row is None:
                print(f"{actuator}: {level:.0%} not reached within {report['steps_done']:,} steps "
                      f"({report['wall_time']:.0f} s); best {report['best_success_rate']:.0%}")
            else:
                steps = int(row["step"])
                print(f"{actuator}: {level:.0%} success at {steps:,} env steps ({steps / PAPER_BUDGET:.0%} of the "
                      f"paper's 4M), {float(row['wall_time']):.0f} s wall time, mean |error| "
                      f"{float(row['mean_abs_error']):.2f} deg")
        print(f"{actuator}: run in {run_dir}")


if __name__ == "__main__":
    main()
