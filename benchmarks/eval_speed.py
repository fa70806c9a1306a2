"""Evaluation throughput: rollouts per second of a ``pivotctl eval`` sweep with 1 and 2 workers, as a user gets them.

Each worker count runs in a fresh Python process of its own, as ``pivotctl eval --workers N`` does
when run as a command: the process loads the policy (importing torch), makes the sweep's cells (the
example policy, both backends, parts 1-3, nine targets) and runs them with ``pivotctl.sweep.sweep``.
Nothing is warm from the other worker count's run. The sweep's time is that call's, start-up of the
spawned workers included; the command's time is the whole process, from the interpreter's start to
its exit, as the shell times ``pivotctl eval`` (less its printing). Each ratio is 2 workers' rate over
1 worker's; the runs' results must agree cell by cell. With ``--repeats N`` each worker count runs N
times, alternating, and the run with the fastest sweep counts (other work on the machine only slows
a run down); each run says how much CPU time it used and how much other processes took meanwhile.

    python benchmarks/eval_speed.py [--runs 4] [--repeats 1] [--policy examples/policy-position-part1]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import subprocess
import sys
import time

BACKENDS, PARTS, TARGETS = ["mujoco", "pybullet"], ["1", "2", "3"], [-40, -30, -20, -10, 0, 10, 20, 30, 40]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="examples/policy-position-part1")
    parser.add_argument("--runs", type=int, default=4, help="runs per cell")
    parser.add_argument("--repeats", type=int, default=1, help="runs of each worker count, alternating; the fastest "
                                                                "counts (on a machine with other work)")
    parser.add_argument("--only", type=int, metavar="WORKERS",
                        help="run one sweep with this many workers here and print its time and results as JSON "
                             "(what each fresh process of the benchmark does)")
    args = parser.parse_args()
    if args.only is not None:
        one_sweep(args.policy, args.runs, args.only)
        return
    print(f"machine: {platform.machine()} python {platform.python_version()}, {os.cpu_count()} cores; "
          f"{len(BACKENDS) * len(PARTS) * len(TARGETS)} cells x {args.runs} runs")
    best: dict[int, dict] = {}
    for _ in range(args.repeats):
        for workers in (1, 2):
            before, start = cpu_seconds(), time.perf_counter()
            child = subprocess.run([sys.executable, __file__, "--policy", args.policy, "--runs", str(args.runs),
                                    "--only", str(workers)], stdout=subprocess.PIPE, text=True, check=True)
            run = {**json.loads(child.stdout.splitlines()[-1]), "command_s": time.perf_counter() - start}
            used = [b - a for a, b in zip(before, cpu_seconds(), strict=True)]
            rollouts = sum(r["runs"] for r in run["results"])
            success = sum(r["runs"] * r["success_rate"] for r in run["results"]) / rollouts
            print(f"{workers} worker(s): {rollouts} rollouts; sweep {run['sweep_s']:.1f} s, {rollouts / run['sweep_s']:.1f} "
                  f"rollouts/s; command {run['command_s']:.1f} s (mean {success:.1%} success; CPU {used[0]:.1f} s, "
                  f"other processes' {used[1] - used[0]:.1f} s)")
            if workers in best and run["results"] != best[workers]["results"]:
                sys.exit(f"the results of {workers} worker(s) changed between runs")
            best[workers] = min(best.get(workers, run), run, key=lambda r: r["sweep_s"])
    same = best[1]["results"] == best[2]["results"]
    print(f"results identical cell by cell: {'yes' if same else 'NO'}")
    print(f"ratio 2 workers / 1 worker: sweep {best[1]['sweep_s'] / best[2]['sweep_s']:.2f}, "
          f"command {best[1]['command_s'] / best[2]['command_s']:.2f}")
    if not same:
        sys.exit(1)


def cpu_seconds() -> tuple[float, float]:
    """CPU seconds used so far by this process's finished children, and by the whole machine (Linux's
    /proc/stat; nan elsewhere): what other work took from a run shows as the difference."""
    times = os.times()
    children = times.children_user + times.children_system
    try:
        with open("/proc/stat") as stat:
            ticks = [int(x) for x in stat.readline().split()[1:8]]
    except OSError:
        return children, math.nan
    return children, (sum(ticks) - ticks[3] - ticks[4]) / os.sysconf("SC_CLK_TCK")  # less idle and iowait


def one_sweep(policy_path: str, runs: int, workers: int) -> None:
    """Load the policy and run the sweep as ``pivotctl eval`` does; print the sweep's time and results as JSON."""
    from pivotctl.policy import load_policy
    from pivotctl.sweep import cells, sweep

    learned = load_policy(policy_path)
    todo = cells(str(learned.path), learned.spec, BACKENDS, PARTS, TARGETS, runs, 0)
    start = time.perf_counter()
    results = sweep(todo, workers=workers)
    sweep_s = time.perf_counter() - start
    print(json.dumps({"sweep_s": sweep_s, "results": [dataclasses.asdict(r) for r in results]}))


if __name__ == "__main__":
    main()
