"""Recording's cost: an eval sweep's wall time with every rollout recorded to Rerun, against none.

The same sweep (a policy on both backends, part 1, nine targets) runs without recording and with
``--record`` of every run, alternately, in one process; the ratio is recorded over plain. Goal:
recording adds under 20%.

    python benchmarks/record_overhead.py [--policy examples/policy-position-part1] [--runs 4] [--repeats 2]
"""

from __future__ import annotations

import argparse
import platform
import tempfile
import time

from pivotctl.policy import load_policy
from pivotctl.sweep import cells, sweep

TARGETS = [-40, -30, -20, -10, 0, 10, 20, 30, 40]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="examples/policy-position-part1")
    parser.add_argument("--runs", type=int, default=4, help="runs per cell")
    parser.add_argument("--repeats", type=int, default=2, help="timings of each variant (the fastest counts)")
    args = parser.parse_args()
    learned = load_policy(args.policy)
    print(f"machine: {platform.machine()} python {platform.python_version()}; {args.policy}, mujoco and pybullet, "
          f"part 1, {len(TARGETS)} targets x {args.runs} runs, 1 worker")
    best = {"plain": float("inf"), "recorded": float("inf")}
    for _ in range(args.repeats):
        for variant in best:
            with tempfile.TemporaryDirectory() as folder:
                todo = cells(str(learned.path), learned.spec, ["mujoco", "pybullet"], ["1"], TARGETS, args.runs, 0,
                             record=folder if variant == "recorded" else None)
                start = time.perf_counter()
                sweep(todo, workers=1)
                best[variant] = min(best[variant], time.perf_counter() - start)
    rollouts = 2 * len(TARGETS) * args.runs
    for variant, seconds in best.items():
        print(f"{variant}: {rollouts} rollouts in {seconds:.2f} s ({rollouts / seconds:.1f} rollouts/s)")
    print(f"ratio recorded / plain: {best['recorded'] / best['plain']:.3f} (goal: under 1.20)")


if __name__ == "__main__":
    main()
