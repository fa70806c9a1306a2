"""Policy inference with stable-baselines3 (torch) against the exported ONNX folder (onnxruntime).

Three figures, each for both forms of the same policy, in one run:

- one call with one observation (what the deploy loop makes every control step), median and p99,
  and with a batch of 64 (what evaluation makes), per observation;
- the deploy loop's compute on the cycles that run the policy (the policy call with its checks, then
  the cycle's smoother update and write), on the mock robot in lock-step over several targets;
- ``pivotctl deploy``'s start-up: wall time of a whole ``pivotctl deploy --duration 0.01`` in a fresh
  process (imports, policy load, connect, a few cycles, brake, report), median over repeats.

The baseline is stable-baselines3's ``predict``; ratios are ONNX / SB3.

    python benchmarks/policy_inference.py [--policy examples/policy-deploy] [--calls 5000] [--starts 5]
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from pivotctl.deploy import DeployLoop, MockSetup, mock_robot
from pivotctl.export import check_observations
from pivotctl.policy import LearnedPolicy, load_policy
from pivotctl.robots.limits import cell_limits
from pivotctl.robots.smoother import Smoother

TARGETS = (-30.0, -10.0, 15.0, 35.0)


def per_call(policy: LearnedPolicy, observations: np.ndarray, batch: int) -> np.ndarray:
    """Seconds per observation of ``act_batch`` on batches of ``batch``."""
    times = []
    for start in range(0, len(observations) - batch + 1, batch):
        chunk = observations[start:start + batch]
        begin = time.perf_counter()
        policy.act_batch(chunk)
        times.append((time.perf_counter() - begin) / batch)
    return np.array(times)


def loop_compute(policy: LearnedPolicy) -> tuple[np.ndarray, list[str]]:
    """Compute per cycle (s) of the deploy loop in lock-step, and the outcomes, over :data:`TARGETS`."""
    spec = policy.spec
    scene = spec.scene
    limits = cell_limits(scene, spec.smoothing)
    compute, outcomes = [], []
    for i, target in enumerate(TARGETS):
        acting: list[float] = []

        def timed(obs: np.ndarray, acting: list[float] = acting) -> np.ndarray:
            begin = time.perf_counter()
            action = policy.act(obs)
            acting.append(time.perf_counter() - begin)
            return action

        robot, sensor, joints = mock_robot(scene, spec.part, limits, MockSetup(seed=i))
        loop = DeployLoop(timed, spec.observation, scene, robot, sensor, joints, Smoother(limits), part=scene.part(spec.part))
        outcomes.append(loop.run(target, 10.0).outcome)
        robot.close()
        first_cycles = loop.compute_times[:: round(scene.sim.control_dt / limits.period)]
        compute += [a + c for a, c in zip(acting, first_cycles, strict=False)]  # the policy call + its cycle's smoother
    return np.array(compute), outcomes


def start_up(policy: str, repeats: int) -> np.ndarray:
    """Wall seconds of whole ``pivotctl deploy`` processes that stop after 0.01 s."""
    times = []
    for _ in range(repeats):
        begin = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pivotctl", "deploy", policy, "--target", "20", "--duration", "0.01",
                        "--json"], capture_output=True, check=False)
        times.append(time.perf_counter() - begin)
    return np.array(times)


def describe(values: np.ndarray, unit: float = 1e6, label: str = "us") -> str:
    return f"median {np.median(values) * unit:.1f} {label}, p99 {np.percentile(values, 99) * unit:.1f} {label}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="examples/policy-deploy", help="run folder with an export/ inside")
    parser.add_argument("--calls", type=int, default=5000)
    parser.add_argument("--starts", type=int, default=5, help="deploy processes started per form")
    args = parser.parse_args()
    forms = {"sb3": args.policy, "onnx": str(Path(args.policy) / "export")}
    policies = {name: load_policy(path) for name, path in forms.items()}
    print(f"machine: {platform.machine()} python {platform.python_version()}; policy {args.policy}")
    observations = check_observations(policies["sb3"].observation_size, count=args.calls * 4, seed=0)
    medians: dict[str, dict[str, float]] = {}
    for name, policy in policies.items():
        single = per_call(policy, observations[: args.calls], 1)
        batched = per_call(policy, observations, 64)
        compute, outcomes = loop_compute(policy)
        starts = start_up(forms[name], args.starts)
        medians[name] = {"single": np.median(single), "batch": np.median(batched), "loop": np.median(compute),
                         "start": np.median(starts)}
        print(f"{name}: one observation per call {describe(single)}; batch of 64 {describe(batched)} per observation")
        print(f"{name}: deploy loop compute on policy cycles {describe(compute)} ({outcomes.count('success')}/"
              f"{len(outcomes)} successes)")
        print(f"{name}: pivotctl deploy start-up {describe(starts, 1.0, 's')}")
    ratios = {key: medians["onnx"][key] / medians["sb3"][key] for key in medians["sb3"]}
    print("ratio onnx / sb3 (medians): " + ", ".join(f"{key} {value:.2f}" for key, value in ratios.items()))


if __name__ == "__main__":
    main()
