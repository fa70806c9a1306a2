"""Deployable policy: the learned policy through ruckig against the scripted oracle, off-grid targets, both simulators.

Runs two ``pivotctl eval --backend all --json`` sweeps over parts x off-grid targets: the learned
policy through ruckig (its own contract's limits; ``--smoothing ruckig`` with the default robot
limits added if it was trained without), and the scripted controller through ruckig believing the
evaluated cell (the oracle). Prints success per simulator and part, drops, the median time to
success of each, their ratio, the learned policy's failing cells and a markdown table.
Goal (issue 13, first point): the learned policy succeeds on at least 97% of the runs on each
simulator and 95% on each part, with a median time to success at most 10% above the oracle's.
``pivotctl eval`` stores per cell only the mean episode length of the successful runs (success is
declared after ``hold_steps`` in the zone, so it includes the hold): the median is taken over the
cells both controllers succeed in, of those per-cell means x control_dt, not over single runs.

    python benchmarks/deploy_policy.py [--policy examples/policy-deploy] [--runs 10] [--targets=-39,...,39] [--json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from cross_simulator import EvalError, evaluate  # the same sweep on both backends (benchmarks/ is on the path)

from pivotctl.policy import PolicyError, load_policy
from pivotctl.robots.limits import load_limits
from pivotctl.scene import load_scene

DEFAULT_POLICY = "examples/policy-deploy"
TARGETS = "-39,-33,-27,-21,-15,-9,-5,-3,-1,1,3,5,9,15,21,27,33,39"
"""None on the 10-degree grid that training evaluates on."""
SIM_GOAL, PART_GOAL, TIME_GOAL = 0.97, 0.95, 1.10
NAMES = {"mujoco": "MuJoCo", "pybullet": "PyBullet"}
Cells = list[dict[str, Any]]


class BadInput(Exception):
    """Input that this script refuses; one line."""


def rate(cells: Cells, key: str = "success_rate") -> float:
    """``key`` over ``cells``, weighted by their runs."""
    return sum(c[key] * c["runs"] for c in cells) / sum(c["runs"] for c in cells)


def figures(report: dict, control_dt: float) -> dict[str, Any]:
    """Success per backend, part and both, drops, times to success per cell (s) and failing cells."""
    cells = report["cells"]
    backends, parts = dict.fromkeys(c["backend"] for c in cells), dict.fromkeys(c["part"] for c in cells)
    times = {f"{c['backend']}/{c['part']}/{c['target']:g}": c["steps_to_success"] * control_dt
             for c in cells if c["steps_to_success"] is not None}
    return {"success": rate(cells), "per_backend": report["summary"]["per_backend"], "per_part": report["summary"]["per_part"],
            "per_backend_part": {b: {p: rate([c for c in cells if c["backend"] == b and c["part"] == p]) for p in parts}
                                 for b in backends},
            "drops": {b: rate([c for c in cells if c["backend"] == b], "drop_rate") for b in backends},
            "median_time_s": statistics.median(times.values()) if times else None, "times_s": times,
            "failing": [{k: c[k] for k in ("backend", "part", "target", "success_rate", "drop_rate")}
                        for c in cells if c["success_rate"] < 1]}


def plain(data: Any) -> Any:
    """``data`` as JSON gives it back (tuples as lists), for comparing run-file tables."""
    return json.loads(json.dumps(data))


def setup(policy: str) -> tuple[dict[str, tuple[list[str], float]], list[str]]:
    """Each controller's ``pivotctl eval`` source options and control step (s); notes on the comparison."""
    if not Path(policy).exists():
        raise BadInput(f"no policy at {policy}")
    try:
        spec = load_policy(policy).spec
    except PolicyError as exc:
        raise BadInput(str(exc)) from exc
    cell, notes = load_scene(), []
    if spec.smoothing is None:
        notes.append("the policy was trained without smoothing: evaluated with --smoothing ruckig, the default limits")
    elif plain(spec.smoothing) != plain(load_limits(None, cell).to_dict()):
        notes.append("the policy's ruckig limits differ from the default ones the oracle runs with")
    if dataclasses.replace(spec.scene, randomize=cell.randomize) != cell:
        notes.append("the policy's nominal cell differs from the default cell the oracle runs in")
    return {"learned": ([policy] + (["--smoothing", "ruckig"] if spec.smoothing is None else []),
                        spec.scene.sim.control_dt),
            "oracle": (["--controller", "scripted", "--smoothing", "ruckig"], cell.sim.control_dt)}, notes


def compare(results: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Median times over the cells both controllers succeed in (overall and per backend), their ratio, the goals."""
    ours, oracle = results["learned"], results["oracle"]
    paired = sorted(set(ours["times_s"]) & set(oracle["times_s"]))

    def median(r: dict[str, Any], prefix: str = "") -> float | None:
        keys = [k for k in paired if k.startswith(prefix)]
        return statistics.median(r["times_s"][k] for k in keys) if keys else None

    medians = {label: median(r) for label, r in results.items()}
    ratio = medians["learned"] / medians["oracle"] if paired else None
    goals = {f"success >= {SIM_GOAL:.0%} on each simulator": min(ours["per_backend"].values()) >= SIM_GOAL,
             f"success >= {PART_GOAL:.0%} on each part": min(ours["per_part"].values()) >= PART_GOAL,
             f"median time to success <= {TIME_GOAL:.2f} x the oracle's": ratio is not None and ratio <= TIME_GOAL}
    return {"paired_cells": len(paired), "median_time_s": medians, "time_ratio": ratio,
            "median_time_s_per_backend": {label: {b: median(r, f"{b}/") for b in r["per_backend"]}
                                          for label, r in results.items()},
            "goals": goals, "goal_met": all(goals.values())}


def show(results: dict[str, dict[str, Any]], c: dict[str, Any]) -> None:
    """The figures, failing cells, markdown table and verdicts as text."""
    for label, r in results.items():
        print(f"{label} ({r['wall_s']:.0f} s): success {r['success']:.1%}; "
              + ", ".join(f"{NAMES.get(b, b)} {v:.1%}" for b, v in r["per_backend"].items())
              + "; per part " + ", ".join(f"{p}: {v:.1%}" for p, v in r["per_part"].items())
              + "; drops " + ", ".join(f"{NAMES.get(b, b)} {v:.1%}" for b, v in r["drops"].items())
              + (f"; median time to success {r['median_time_s']:.2f} s over its {len(r['times_s'])} cells with a success"
                 if r["median_time_s"] is not None else "; no success"))
    m = c["median_time_s"]
    print(f"median time to success over the {c['paired_cells']} cells both succeed in (per-cell mean of the successful "
          f"runs x control_dt, hold included): learned {m['learned']:.2f} s, oracle {m['oracle']:.2f} s, "
          f"ratio {c['time_ratio']:.3f}" if c["paired_cells"] else "median time to success: no cell in which both succeed")
    for label, r in results.items():
        print(f"{label} failing cells ({len(r['failing'])}): " + (", ".join(
            f"{NAMES.get(f['backend'], f['backend'])} part {f['part']} {f['target']:+g}: {f['success_rate']:.0%}"
            + (f" (drops {f['drop_rate']:.0%})" if f["drop_rate"] else "") for f in r["failing"]) or "none"))
    parts = list(results["learned"]["per_part"])
    print("\n| controller | backend | " + " | ".join(f"part {p}" for p in parts)
          + " | all | drops | median time to success (paired cells) |")
    print("| --- | --- |" + " --- |" * (len(parts) + 3))
    for label, r in results.items():
        for b, by_part in r["per_backend_part"].items():
            t = c["median_time_s_per_backend"][label][b]
            print(f"| {label} | {NAMES.get(b, b)} | " + " | ".join(f"{by_part[p]:.1%}" for p in parts)
                  + f" | {r['per_backend'][b]:.1%} | {r['drops'][b]:.1%} | {'-' if t is None else f'{t:.2f} s'} |")
    print()
    ours = results["learned"]
    sim, part = min(ours["per_backend"].items(), key=lambda x: x[1]), min(ours["per_part"].items(), key=lambda x: x[1])
    worst = [f"lowest {NAMES.get(sim[0], sim[0])} {sim[1]:.1%}", f"lowest part {part[0]} {part[1]:.1%}",
             "no paired cell" if c["time_ratio"] is None else f"ratio {c['time_ratio']:.3f}"]
    for (goal, met), figure in zip(c["goals"].items(), worst, strict=True):
        print(f"goal: {goal}: {'met' if met else 'not met'} ({figure})")
    print(f"goal (issue 13, first point): {'met' if c['goal_met'] else 'not met'}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default=DEFAULT_POLICY, help="run folder, policy .zip or exported folder")
    parser.add_argument("--targets", default=TARGETS, help="comma-separated targets, deg (negative first: --targets=-39,...)")
    parser.add_argument("--runs", type=int, default=10, help="runs per cell")
    parser.add_argument("--parts", default="1,2,3")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--out", type=Path, default=None, help="folder to keep the eval results in (default: a temp folder)")
    args = parser.parse_args()
    start, results = time.perf_counter(), dict[str, dict[str, Any]]()
    try:
        controllers, notes = setup(args.policy)
        work = args.out or Path(tempfile.mkdtemp(prefix="deploy-policy-"))
        for label, (source, control_dt) in controllers.items():
            began = time.perf_counter()
            options = [f"--targets={args.targets}", "--seed", str(args.seed), "--workers", str(args.workers)]
            results[label] = figures(evaluate(source, args.parts, args.runs, work / label, options), control_dt)
            results[label]["wall_s"] = round(time.perf_counter() - began, 1)
    except (BadInput, EvalError) as exc:
        print(f"{Path(__file__).name}: {exc}", file=sys.stderr)
        return 2
    comparison, machine = compare(results), f"{platform.machine()} python {platform.python_version()}"
    if args.json:
        print(json.dumps({"machine": machine, "policy": args.policy, "targets": args.targets, "runs": args.runs,
                          "parts": args.parts, "seed": args.seed, "notes": notes, "controllers": results, **comparison,
                          "results": str(work), "wall_s": round(time.perf_counter() - start, 1)}))
        return 0
    print(f"machine: {machine}; policy {args.policy}; parts {args.parts}, targets {args.targets}, {args.runs} runs per "
          f"cell, seed {args.seed}, ruckig smoothing, both simulators")
    for note in notes:
        print(f"note: {note}")
    show(results, comparison)
    print(f"results in {work} ({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
