"""Evaluation throughput: rollouts per second of a ``pivotctl eval`` sweep with 1 and 2 workers.

The same sweep (the example policy, both backends, parts 1-3, nine targets) is run once per worker
count in one run; the ratio is the speed-up of 2 workers over 1.

    python benchmarks/eval_speed.py [--runs 4] [--policy examples/policy-position-part1]
"""

from __future__ import annotations

import argparse
import platform
import time

from pivotctl.policy import load_policy
from pivotctl.sweep import cells, sweep


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="examples/policy-position-part1")
    parser.add_argument("--runs", type=int, default=4, help="runs per cell")
    args = parser.parse_args()
    learned = load_policy(args.policy)
    policy = str(learned.path)
    targets = [-40, -30, -20, -10, 0, 10, 20, 30, 40]
    todo = cells(policy, learned.spec, ["mujoco", "pybullet"], ["1", "2", "3"], targets, args.runs, 0)
    rollouts = len(todo) * args.runs
    print(f"machine: {platform.machine()} python {platform.python_version()}; {len(todo)} cells x {args.runs} runs")
    rates = {}
    for workers in (1, 2):
        start = time.perf_counter()
        results = sweep(todo, workers=workers)
        elapsed = time.perf_counter() - start
        rates[workers] = rollouts / elapsed
        print(f"{workers} worker(s): {rollouts} rollouts in {elapsed:.1f} s, {rates[workers]:.1f} rollouts/s "
              f"(mean {sum(r.runs * r.success_rate for r in results) / rollouts:.1%} success)")
    print(f"ratio 2 workers / 1 worker: {rates[2] / rates[1]:.2f}")


if __name__ == "__main__":
    main()
