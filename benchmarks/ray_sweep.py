"""The same eval sweep on local workers and on Ray, in one run: wall time, and how it grows with the cells.

For each sweep size (cells = backends x parts x targets, ``--runs`` runs each) it times
``pivotctl eval POLICY --workers N --json`` and ``pivotctl eval POLICY --executor ray --json`` as
fresh processes, as a user runs them: each pays its own start (local worker processes; a local Ray
of N CPUs started for the sweep and stopped after). It checks that both give the same cells, prints
the ratio Ray / local per size, and with ``--plot`` draws wall time against cells for each.
Goal (issue 15): Ray's wall time at most 1.15x the local one.

    python benchmarks/ray_sweep.py [--policy examples/policy-position-part1] [--workers 2] [--runs 4]
        [--targets 3,9,27] [--plot docs/ray_sweep.png]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

GOAL = 1.15


def targets(count: int) -> str:
    """``count`` targets spread across -40..40 deg."""
    step = 80 / max(count - 1, 1)
    return ",".join(f"{-40 + i * step:.2f}" for i in range(count))


def timed(argv: list[str]) -> tuple[float, dict]:
    """Wall time and JSON report of one ``pivotctl`` run."""
    start = time.perf_counter()
    done = subprocess.run(argv, check=True, capture_output=True, text=True,
                          env=os.environ | {"RAY_USAGE_STATS_ENABLED": "0"})
    return time.perf_counter() - start, json.loads(done.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="examples/policy-position-part1")
    parser.add_argument("--workers", type=int, default=2, help="local workers, and the CPUs of the local Ray")
    parser.add_argument("--runs", type=int, default=4, help="runs per cell")
    parser.add_argument("--targets", default="3,9,27", help="target counts, one sweep each (x 2 backends x 3 parts)")
    parser.add_argument("--plot", type=Path, default=None, help="PNG of wall time against cells")
    args = parser.parse_args()
    base = ["pivotctl", "eval", args.policy, "--backend", "all", "--parts", "1,2,3", "--runs", str(args.runs), "--json"]
    print(f"machine: {platform.machine()} python {platform.python_version()}, {os.cpu_count()} cores; "
          f"{args.workers} local workers against a local Ray of {args.workers} CPUs; {args.runs} runs per cell")
    rows = []
    for count in map(int, args.targets.split(",")):
        sweep = [*base, "--targets", targets(count)]
        local, local_report = timed([*sweep, "--workers", str(args.workers)])
        ray, ray_report = timed([*sweep, "--executor", "ray"])
        same = local_report["cells"] == ray_report["cells"]
        cells = len(local_report["cells"])
        rows.append((cells, local, ray))
        print(f"{cells:4d} cells: local {local:6.1f} s, ray {ray:6.1f} s, ratio ray / local {ray / local:.2f}; "
              f"same cells: {same}")
    worst = max(ray / local for _, local, ray in rows)
    largest = rows[-1][2] / rows[-1][1]
    print(f"ratio at the largest sweep {largest:.2f}, worst {worst:.2f} (goal at most {GOAL}): "
          f"{'met' if largest <= GOAL else 'not met'} at the largest sweep")
    if args.plot:
        figure, axes = plt.subplots(figsize=(6, 4))
        cells = [c for c, _, _ in rows]
        axes.plot(cells, [local for _, local, _ in rows], "o-", label=f"local, {args.workers} workers")
        axes.plot(cells, [ray for _, _, ray in rows], "s-", label=f"Ray, {args.workers} CPUs (started for the sweep)")
        axes.set(xlabel=f"cells ({args.runs} runs each)", ylabel="wall time, s", title="eval sweep: local workers and Ray")
        axes.grid(alpha=0.3)
        axes.legend()
        figure.tight_layout()
        figure.savefig(args.plot, dpi=120)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
