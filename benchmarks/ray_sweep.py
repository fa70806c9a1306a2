"""The same eval sweep on local workers and on Ray, in one run: wall time, and how it grows with the cells.

For each sweep size (cells = backends x parts x targets, ``--runs`` runs each) it times, as fresh
processes, as a user runs them: ``pivotctl eval POLICY --workers N --json`` (local worker processes),
``pivotctl eval POLICY --executor ray --json`` (a local Ray of N CPUs started for the sweep and
stopped after), and the same with ``--address`` of a Ray of N CPUs that this script keeps running
(as a cluster is used: its idle workers stay, with their imports and the policy loaded). It checks
that all give the same cells, prints the ratios to local per size, and with ``--plot`` draws wall
time against cells for each. Goal (issue 15): Ray's wall time at most 1.15x the local one.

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
import ray

from pivotctl import cluster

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
    cluster.start(num_cpus=args.workers)
    address = ray.get_runtime_context().gcs_address
    rows = []
    try:
        for count in map(int, args.targets.split(",")):
            sweep = [*base, "--targets", targets(count)]
            local, local_report = timed([*sweep, "--workers", str(args.workers)])
            started, started_report = timed([*sweep, "--executor", "ray"])
            running, running_report = timed([*sweep, "--executor", "ray", "--address", address])
            same = local_report["cells"] == started_report["cells"] == running_report["cells"]
            cells = len(local_report["cells"])
            rows.append((cells, local, started, running))
            print(f"{cells:4d} cells: local {local:6.1f} s; Ray started for it {started:6.1f} s ({started / local:.2f}x); "
                  f"running Ray {running:6.1f} s ({running / local:.2f}x); same cells: {same}")
    finally:
        cluster.stop()
    for name, column in (("Ray started for the sweep", 2), ("running Ray", 3)):
        ratios = [row[column] / row[1] for row in rows]
        print(f"{name}: ratio to local {min(ratios):.2f}-{max(ratios):.2f}, {ratios[-1]:.2f} at the largest sweep "
              f"(goal at most {GOAL}): {'met' if max(ratios) <= GOAL else 'not met at every size'}")
    if args.plot:
        figure, axes = plt.subplots(figsize=(6, 4))
        cells = [row[0] for row in rows]
        axes.plot(cells, [row[1] for row in rows], "o-", label=f"local, {args.workers} workers")
        axes.plot(cells, [row[2] for row in rows], "s-", label=f"Ray, {args.workers} CPUs, started for the sweep")
        axes.plot(cells, [row[3] for row in rows], "^-", label=f"Ray, {args.workers} CPUs, already running (--address)")
        axes.set(xlabel=f"cells ({args.runs} runs each)", ylabel="wall time, s", title="eval sweep: local workers and Ray")
        axes.grid(alpha=0.3)
        axes.legend()
        figure.tight_layout()
        figure.savefig(args.plot, dpi=120)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
