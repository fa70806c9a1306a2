"""Deploy sweep: how often a policy pivots the part on the mock robot under latency, sensor noise and delay.

Deploys the policy in closed loop on the mock driver, in lock-step, on the code path of ``pivotctl
deploy POLICY --driver mock`` (``mock_robot``, ``DeployLoop`` with the ruckig ``Smoother``, the
limits, start perturbation and duration that the command picks), over off-grid targets, parts,
both plants and several disturbance conditions: nominal, the mock's setpoint latency, part-sensor
noise and part-sensor delay alone, and combined. Run ``r`` of every cell has seed ``--seed + r``,
so conditions are compared on the same start perturbations and the result is reproducible.

Prints, per condition and plant, the success rate, drop rate, runs with faults and the median time
to success; then the overall rates, the weakest condition and a markdown table.
Goal (issue 13): at least 95% deployed on the mock with latency 1-2 cycles, sensor noise 0.1-0.2 deg
and sensor delay 1-2 cycles, on both plants, over the target sweep.

    python benchmarks/deploy_sweep.py --policy examples/policy-deploy/export [--parts 1] [--runs 2] [--json]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from pivotctl import backends
from pivotctl.deploy import DeployReport, MockSetup, mock_deploy
from pivotctl.policy import LearnedPolicy, PolicyError, check_contract, load_policy

DEFAULT_POLICY = Path("examples/policy-deploy")
TARGETS = "-37,-29,-21,-13,-5,3,11,19,27,35"
"""Off the 10-degree grid that training evaluates on."""
GOAL = 0.95
CONDITIONS: dict[str, dict[str, float]] = {
    "nominal": {},
    "latency 1": {"latency": 1},
    "latency 2": {"latency": 2},
    "sensor noise 0.1": {"sensor_noise": 0.1},
    "sensor noise 0.2": {"sensor_noise": 0.2},
    "sensor delay 1": {"sensor_delay": 1},
    "sensor delay 2": {"sensor_delay": 2},
    "combined 1/0.1/1": {"latency": 1, "sensor_noise": 0.1, "sensor_delay": 1},
    "combined 2/0.2/2": {"latency": 2, "sensor_noise": 0.2, "sensor_delay": 2},
}
"""Mock options per condition (latency and delay in 2 ms cycles, noise std in deg; combined: latency/noise/delay)."""


def deploy_once(policy: LearnedPolicy, part: str, target: float, setup: MockSetup) -> DeployReport:
    """One ``pivotctl deploy POLICY --driver mock`` run, set up as the command sets it up."""
    loop, arm = mock_deploy(policy, part, setup)
    try:
        return loop.run(target, loop.scene.task.max_steps * loop.scene.sim.control_dt)  # brakes and stops the driver
    finally:
        arm.close()


def summarize(runs: list[tuple[str, DeployReport]]) -> dict[str, Any]:
    """Success and drop rates, runs with faults, median time to success and the failures of (part, report) pairs."""
    reports = [r for _, r in runs]
    n = len(reports)
    times = [r.time_to_success for r in reports if r.outcome == "success" and r.time_to_success is not None]
    return {"runs": n, "success_rate": sum(r.outcome == "success" for r in reports) / n,
            "drop_rate": sum(r.outcome == "dropped" for r in reports) / n,
            "faults": sum(bool(r.faults) for r in reports),
            "median_time_to_success": statistics.median(times) if times else None,
            "failures": [f"part {p} {r.target:+g} {r.outcome}" for p, r in runs if r.outcome != "success"]}


def row_line(name: str, plant: str, s: dict[str, Any]) -> str:
    when = "-" if s["median_time_to_success"] is None else f"{s['median_time_to_success']:.2f} s"
    failures = f"; failed: {', '.join(s['failures'])}" if s["failures"] else ""
    return (f"{name}, {plant}: success {s['success_rate']:.1%}, drops {s['drop_rate']:.1%}, faults {s['faults']}, "
            f"median time to success {when} ({s['runs']} runs){failures}")


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=Path, default=None, help=f"run folder, .zip or export (default {DEFAULT_POLICY})")
    parser.add_argument("--parts", default=None, help="comma-separated catalog parts (default: the policy's part)")
    parser.add_argument("--targets", default=TARGETS, help="comma-separated target angles, deg")
    parser.add_argument("--runs", type=int, default=2, help="runs per cell, seeds --seed .. --seed + runs - 1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--plants", default="mujoco,pybullet")
    parser.add_argument("--conditions", default="all", help="comma-separated names of CONDITIONS, or all")
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = parser.parse_args()
    if args.policy is None:
        if not DEFAULT_POLICY.is_dir():
            parser.error(f"give --policy: the default {DEFAULT_POLICY} does not exist")
        args.policy = DEFAULT_POLICY
    if args.runs < 1:
        parser.error("--runs must be at least 1")
    args.targets = [float(t) for t in args.targets.split(",")]
    args.plants = args.plants.split(",")
    if any(p not in backends.names() for p in args.plants):
        parser.error(f"--plants {args.plants}: choose from {', '.join(backends.names())}")
    args.conditions = list(CONDITIONS) if args.conditions == "all" else args.conditions.split(",")
    unknown = [c for c in args.conditions if c not in CONDITIONS]
    if unknown:
        parser.error(f"unknown conditions {unknown}; choose from {list(CONDITIONS)}")
    return args


def load(args: argparse.Namespace) -> LearnedPolicy:
    """The policy, checked as ``pivotctl deploy`` checks it (contract, actuator, target range)."""
    try:
        policy = load_policy(args.policy)
        check_contract(policy, policy.spec)
    except (PolicyError, ValueError, OSError) as exc:
        sys.exit(f"deploy_sweep: {exc}")
    spec = policy.spec
    if spec.actuator != "position":
        sys.exit(f"deploy_sweep: {policy.path} commands joint torques; the mock takes position setpoints")
    catalog = spec.scene.parts
    args.parts = args.parts.split(",") if args.parts else [spec.part]
    if any(p not in catalog for p in args.parts):
        sys.exit(f"deploy_sweep: parts {args.parts}: the policy's catalog has {', '.join(sorted(catalog))}")
    lo, hi = spec.target_range
    outside = [t for t in args.targets if not lo <= t <= hi]
    if outside:
        sys.exit(f"deploy_sweep: targets {outside} are outside the policy's range [{lo}, {hi}] deg")
    return policy


def main() -> int:
    args = parse_args()
    policy = load(args)
    parts = args.parts
    machine = (f"machine: {platform.machine()} python {platform.python_version()}; policy {policy.path}; parts "
               f"{','.join(parts)}; targets {','.join(f'{t:g}' for t in args.targets)}; {args.runs} runs per cell "
               f"(seeds {args.seed}-{args.seed + args.runs - 1}); lock-step mock, ruckig smoothing"
               + ("; note: the policy was trained without setpoint smoothing" if policy.spec.smoothing is None else ""))
    if not args.json:
        print(machine, flush=True)
    start = time.perf_counter()
    rows, everything = [], []
    for name in args.conditions:
        for plant in args.plants:
            reports = [(part, deploy_once(policy, part, target,
                                          MockSetup(plant=plant, seed=args.seed + run, **CONDITIONS[name])))
                       for part in parts for target in args.targets for run in range(args.runs)]
            everything += reports
            rows.append({"condition": name, "plant": plant, **CONDITIONS[name], **summarize(reports)})
            if not args.json:
                print(row_line(name, plant, rows[-1]), flush=True)
    overall = summarize(everything)
    weakest = min(rows, key=lambda r: r["success_rate"])
    disturbed = [r for r in rows if r["condition"] != "nominal"] or rows
    goal_met = min(r["success_rate"] for r in disturbed) >= GOAL
    wall = time.perf_counter() - start
    if args.json:
        overall.pop("failures")
        print(json.dumps({"machine": machine, "policy": str(policy.path), "parts": parts, "targets": args.targets,
                          "runs": args.runs, "seed": args.seed, "rows": rows, "overall": overall,
                          "minimum": {k: weakest[k] for k in ("condition", "plant", "success_rate")},
                          "goal": GOAL, "goal_met": goal_met, "wall_s": round(wall, 1)}))
        return 0
    print(f"overall: success {overall['success_rate']:.1%}, drops {overall['drop_rate']:.1%}, "
          f"runs with faults {overall['faults']} of {overall['runs']} ({wall:.0f} s)")
    print(f"minimum over conditions: {weakest['success_rate']:.1%} ({weakest['condition']}, {weakest['plant']}); "
          f"goal: at least {GOAL:.0%} under every disturbance on both plants: {'met' if goal_met else 'not met'}")
    print("| condition | plant | success | drops | faults | median time to success |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        when = "-" if r["median_time_to_success"] is None else f"{r['median_time_to_success']:.2f} s"
        print(f"| {r['condition']} | {r['plant']} | {r['success_rate']:.1%} | {r['drop_rate']:.1%} | {r['faults']} | "
              f"{when} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
