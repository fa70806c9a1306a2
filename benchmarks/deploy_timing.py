"""Deploy timing at 500 Hz in real time on the mock robot: the smoother's compute per cycle and overruns.

Deploys the example policy in real time at several targets (each run ends on success or after
``--duration`` seconds) and reports, over all cycles, the smoother's compute time per cycle, the
whole loop's compute per cycle (read, policy every fifth cycle, smoother, write) and the share of
overrun cycles (compute over the 2 ms budget) and late cycles (the mock's clock passed a cycle
boundary before the setpoint arrived). The baseline, measured in the same run, is ruckig's own
``update`` on the same limits and target stream, without the smoother's checks.

    python benchmarks/deploy_timing.py [--policy examples/policy-smoothed-part1] [--duration 10] [--repeats 3]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
from ruckig import InputParameter, OutputParameter, Ruckig, Synchronization

from pivotctl.deploy import DeployLoop, MockSetup, mock_robot
from pivotctl.policy import load_policy
from pivotctl.robots.limits import cell_limits
from pivotctl.robots.smoother import Smoother
from pivotctl.scene import scene_from_dict

TARGETS = (-30.0, -15.0, 10.0, 25.0, 40.0)


def bare_ruckig(limits, targets: np.ndarray, cycles_per_target: int) -> np.ndarray:
    """Seconds per ``Ruckig.update`` with ``pass_to_input``, on the same target stream."""
    otg, inp, out = Ruckig(2, limits.period), InputParameter(2), OutputParameter(2)
    inp.max_velocity = limits.array("max_velocity").tolist()
    inp.max_acceleration = limits.array("max_acceleration").tolist()
    inp.max_jerk = limits.array("max_jerk").tolist()
    inp.synchronization = Synchronization.No
    inp.current_position = targets[0].tolist()
    times = []
    for target in targets:
        inp.target_position = target.tolist()
        for _ in range(cycles_per_target):
            begin = time.perf_counter()
            otg.update(inp, out)
            out.pass_to_input(inp)
            times.append(time.perf_counter() - begin)
    return np.array(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="examples/policy-smoothed-part1")
    parser.add_argument("--duration", type=float, default=10.0, help="longest run per target, s")
    parser.add_argument("--repeats", type=int, default=3, help="runs per target, from different seeds")
    args = parser.parse_args()
    policy = load_policy(args.policy)
    spec = policy.spec
    scene = scene_from_dict(spec.scene)
    limits = cell_limits(scene, spec.smoothing)
    print(f"machine: {platform.machine()} python {platform.python_version()}; period {limits.period * 1e3:.0f} ms, "
          f"real time, targets {TARGETS}")
    smoothing, compute, late, cycles, outcomes, streamed = [], [], 0, 0, [], []
    for i, target in enumerate(TARGETS * args.repeats):
        robot, sensor, joints = mock_robot(scene, spec.part, limits, MockSetup(realtime=True, seed=i))
        loop = DeployLoop(policy.act, spec.observation, scene, robot, sensor, joints, Smoother(limits))
        report = loop.run(target, args.duration)
        robot.close()
        smoothing += loop.smoother_times
        compute += loop.compute_times
        streamed += loop.sent
        late += report.timing["late_cycles"]
        cycles += report.cycles
        outcomes.append(report.outcome)
    print(f"runs: {len(outcomes)}, {outcomes.count('success')} successes")
    smooth_us, compute_us = np.array(smoothing) * 1e6, np.array(compute) * 1e6
    baseline_us = bare_ruckig(limits, np.array(streamed)[:: round(scene.sim.control_dt / limits.period)],
                              round(scene.sim.control_dt / limits.period)) * 1e6
    overruns = int((compute_us > limits.period * 1e6).sum())
    print(f"smoother per cycle: median {np.median(smooth_us):.1f} us, p99 {np.percentile(smooth_us, 99):.1f} us "
          f"(goal: median under 25 us)")
    print(f"bare ruckig update (baseline): median {np.median(baseline_us):.1f} us, "
          f"p99 {np.percentile(baseline_us, 99):.1f} us; "
          f"ratio smoother / baseline {np.median(smooth_us) / np.median(baseline_us):.2f}")
    print(f"loop compute per cycle: median {np.median(compute_us):.1f} us, p99 {np.percentile(compute_us, 99):.1f} us, "
          f"max {compute_us.max():.0f} us")
    print(f"cycles {cycles}: overruns {overruns} ({overruns / cycles:.3%}), late cycles {late} ({late / cycles:.3%}) "
          f"(goal: under 0.1%)")


if __name__ == "__main__":
    main()
