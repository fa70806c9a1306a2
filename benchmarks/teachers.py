"""Scripted teachers on a friction below the one they believe: SMOOTHED against TILTED, through ruckig.

The `deploy` preset's teacher must grip as the policy will, knowing the part but believing the
nominal friction. This runs each scripted tuning through ruckig smoothing on both simulators, on
18 off-grid targets, in the nominal cell (parts 1-3) and at a sliding friction of 0.6
(`examples/held_out.toml`, parts 1-4):

- ``smoothed, oracle``: SMOOTHED given the true cell (the reference of `benchmarks/deploy_policy.py`);
- ``smoothed, believing nominal``: SMOOTHED told the nominal friction;
- ``tilted, believing nominal``: TILTED told the nominal friction (the `deploy` preset's teacher).

Prints success, drops and the median time to success (over runs, hold included) per tuning, cell and
simulator, and a markdown table.

    python benchmarks/teachers.py [--runs 3]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor

from deploy_policy import TARGETS as DEPLOY_TARGETS  # benchmarks/ is on the path

from pivotctl.env import PivotEnv
from pivotctl.robots.limits import cell_limits
from pivotctl.rollout import rollout
from pivotctl.scene import load_scene
from pivotctl.scripted import ScriptedController
from pivotctl.tunings import SMOOTHED, TILTED

TARGETS = tuple(float(t) for t in DEPLOY_TARGETS.split(","))
"""The off-grid targets of `benchmarks/deploy_policy.py`."""
CELLS = {"nominal": (None, ("1", "2", "3")), "friction 0.6": ("examples/held_out.toml", ("1", "2", "3", "4"))}
NOMINAL = "examples/part4.toml"
"""The cell believed: the nominal friction, and part 4 among the parts."""
TEACHERS = {"smoothed, oracle": (SMOOTHED, False), "smoothed, believing nominal": (SMOOTHED, True),
            "tilted, believing nominal": (TILTED, True)}


def episode(job: tuple[str, str, str, str, float, int]) -> tuple[bool, bool, int]:
    """Success, drop and control steps of one episode."""
    teacher, cell, backend, part, target, seed = job
    scene = load_scene(CELLS[cell][0])
    tuning, believing = TEACHERS[teacher]
    env = PivotEnv(scene=scene, part=part, backend=backend, observation="integral", smoothing=cell_limits(scene))
    controller = ScriptedController.for_env(env, load_scene(NOMINAL) if believing else None, tuning)
    result = rollout(env, controller, float(target), seed=seed)
    env.close()
    return result.success, result.dropped, result.steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="runs per target and part")
    args = parser.parse_args()
    if not 1 <= args.runs <= 100:
        parser.error("--runs must be 1-100")
    print(f"machine: {platform.machine()} python {platform.python_version()}; {len(TARGETS)} off-grid targets "
          f"x {args.runs} runs, ruckig smoothing, both simulators")
    table = ["| teacher | cell | MuJoCo | PyBullet | median time to success (MuJoCo / PyBullet) |",
             "| --- | --- | --- | --- | --- |"]
    dt = load_scene().sim.control_dt
    with ProcessPoolExecutor(2) as pool:
        for teacher in TEACHERS:
            for cell, (_, parts) in CELLS.items():
                start = time.perf_counter()
                jobs = {b: [(teacher, cell, b, p, t, 1000 + 7 * i + k) for p in parts for i, t in enumerate(TARGETS)
                            for k in range(args.runs)] for b in ("mujoco", "pybullet")}
                row, times = [], []
                for backend, todo in jobs.items():
                    results = list(pool.map(episode, todo, chunksize=8))
                    wins = [steps * dt for ok, _, steps in results if ok]
                    rate, drops = len(wins) / len(results), sum(d for _, d, _ in results) / len(results)
                    failed = [f"{j[3]}@{j[4]:+g}{'D' if r[1] else 'T'}"
                              for j, r in zip(todo, results, strict=True) if not r[0]]
                    median = statistics.median(wins) if wins else float("nan")
                    print(f"{teacher}, {cell}, {backend}: success {rate:.1%}, drops {drops:.1%}, median time to success "
                          f"{median:.2f} s ({len(results)} runs)" + (f"; failed {' '.join(failed[:12])}" if failed else ""))
                    row.append(f"{rate:.1%}")
                    times.append(f"{median:.2f} s")
                print(f"  ({time.perf_counter() - start:.0f} s)")
                table.append(f"| {teacher} | {cell} | {row[0]} | {row[1]} | {' / '.join(times)} |")
    print("\n".join(table))


if __name__ == "__main__":
    sys.exit(main())
