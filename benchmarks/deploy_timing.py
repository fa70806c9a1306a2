"""Deploy timing at 500 Hz in real time on the mock robot: compute per cycle, the policy's deadline's cost, overruns.

Deploys the policy in real time at several targets (each run ends on success or after ``--duration``
seconds), each target and seed twice in turn: with the policy's inference under its deadline, in a
worker thread (:mod:`pivotctl.deadline`, as deploy runs it), and with the policy called directly in
the loop's thread (the baseline: deploy before the deadline). Both sets of runs share the machine's
state, so their difference is the worker's hand-off. It reports:

- the loop's compute per cycle (the policy's action with its checks on the cycles that run it, then
  the smoother and the write), median and p99, on the cycles that run the policy and on all, for
  both, and the deadline's cost as a share of the 2 ms cycle (goal: under 10%);
- the hand-off alone: an identity function under a deadline, called once a control step;
- the smoother's compute per cycle against ruckig's own ``update`` on the same limits and target
  stream (without the smoother's checks);
- the share of overrun cycles (compute over the cycle) and late cycles (the mock's clock passed a
  cycle boundary before the setpoint arrived).

    python benchmarks/deploy_timing.py [--policy examples/policy-deploy/export] [--duration 5] [--repeats 2]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from ruckig import InputParameter, OutputParameter, Ruckig, Synchronization

from pivotctl import deploy
from pivotctl.deploy import DeployLoop, MockSetup, mock_deploy
from pivotctl.policy import load_policy
from pivotctl.robots.limits import cycles_in_step

TARGETS = (-30.0, -15.0, 10.0, 25.0, 40.0)
WATCHDOG = 1000
"""The mock's watchdog, cycles (2 s): a timing run ends on success or time, not on a loaded machine's stall."""


class DirectCall:
    """The baseline's policy call: in the loop's own thread, with no deadline (the interface of DeadlineCall)."""

    busy = False

    def __init__(self, function: Callable[[Any], Any], deadline: float, cancel: Callable[[], None] | None = None,
                 what: str = "result") -> None:
        self.function, self._argument = function, None

    def submit(self, argument: Any) -> None:
        self._argument = argument

    def result(self, timeout: float) -> tuple[bool, Any]:
        return True, self.function(self._argument)

    def abandon(self) -> None:
        """Nothing runs in the background."""

    def close(self) -> None:
        """No thread to end."""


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


def per_cycle(loop: DeployLoop) -> tuple[np.ndarray, np.ndarray]:
    """The compute of every control cycle of ``loop``'s run, s, and which of them ran the policy (the first
    of each control step: the action with its checks, before the cycle's smoother and write)."""
    compute, acting = np.array(loop.compute_times), np.zeros(len(loop.compute_times), dtype=bool)
    first, period, control_dt = 0, loop.limits.period, loop.scene.sim.control_dt
    for step, act in enumerate(loop.act_times):
        if first >= len(compute):
            break
        compute[first] += act
        acting[first] = True
        first += cycles_in_step(step, period, control_dt)
    return compute, acting


def hand_off(calls: int, spacing: float) -> np.ndarray:
    """Seconds per call of an identity function under a deadline, one call every ``spacing`` s (as the loop
    calls the policy once a control step: the worker sleeps in between): the thread hand-off alone."""
    call, times = deploy.DeadlineCall(lambda argument: argument, 1.0), []
    for i in range(calls):
        time.sleep(spacing)
        begin = time.perf_counter()
        call(i)
        times.append(time.perf_counter() - begin)
    call.close()
    return np.array(times)


def describe(values_us: np.ndarray) -> str:
    return f"median {np.median(values_us):.1f} us, p99 {np.percentile(values_us, 99):.1f} us"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="examples/policy-deploy/export")
    parser.add_argument("--duration", type=float, default=5.0, help="longest run per target, s")
    parser.add_argument("--repeats", type=int, default=2, help="runs per target and way of calling, from different seeds")
    args = parser.parse_args()
    policy = load_policy(args.policy)
    spec = policy.spec
    ways = {"under the deadline": deploy.DeadlineCall, "called directly": DirectCall}
    compute: dict[str, list[np.ndarray]] = {way: [] for way in ways}
    acting: dict[str, list[np.ndarray]] = {way: [] for way in ways}
    smoothing, late, cycles, outcomes, streamed = [], 0, 0, [], []
    load_before = os.getloadavg()[0]
    for i, target in enumerate(TARGETS * args.repeats):
        for way, call in ways.items():  # in turn, so both see the same machine
            deploy.DeadlineCall = call
            loop, robot = mock_deploy(policy, spec.part, MockSetup(realtime=True, watchdog=WATCHDOG, seed=i))
            report = loop.run(target, args.duration, one_core=True)  # as pivotctl deploy runs it
            robot.close()
            limits = loop.limits
            cycle, policy_cycles = per_cycle(loop)
            compute[way].append(cycle)
            acting[way].append(policy_cycles)
            smoothing += loop.smoother_times
            streamed += loop.sent
            late += report.timing["late_cycles"]
            cycles += report.cycles
            outcomes.append(report.outcome)
    deploy.DeadlineCall = ways["under the deadline"]
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}, load average "
          f"{load_before:.1f} before and {os.getloadavg()[0]:.1f} after; policy {args.policy} ({policy.form}); "
          f"period {limits.period * 1e3:.0f} ms, real time, targets {TARGETS}")
    print(f"runs: {len(outcomes)}, {outcomes.count('success')} successes, {outcomes.count('fault')} faults")
    period_us, medians, p99s = limits.period * 1e6, {}, {}
    for way in ways:
        all_us, policy_mask = np.concatenate(compute[way]) * 1e6, np.concatenate(acting[way])
        medians[way], p99s[way] = np.median(all_us[policy_mask]), np.percentile(all_us[policy_mask], 99)
        print(f"loop compute, policy {way}: on the cycles that run the policy {describe(all_us[policy_mask])}; "
              f"on all cycles {describe(all_us)}")
    cost, cost_p99 = (medians["under the deadline"] - medians["called directly"],
                      p99s["under the deadline"] - p99s["called directly"])
    print(f"the deadline's cost on the cycles that run the policy: median {cost:+.1f} us ({cost / period_us:+.2%} of "
          f"the cycle), p99 {cost_p99:+.1f} us ({cost_p99 / period_us:+.2%}) (goal: under 10%)")
    alone_us = hand_off(500, loop.scene.sim.control_dt) * 1e6
    print(f"the hand-off alone, an identity call every control step: {describe(alone_us)} "
          f"({np.median(alone_us) / period_us:.2%} of the cycle at the median)")
    smooth_us = np.array(smoothing) * 1e6
    step_cycles = round(loop.scene.sim.control_dt / limits.period)
    baseline_us = bare_ruckig(limits, np.array(streamed)[::step_cycles], step_cycles) * 1e6
    print(f"smoother per cycle: {describe(smooth_us)} (goal: median under 25 us); bare ruckig update: "
          f"{describe(baseline_us)}")
    every = np.concatenate([np.concatenate(compute[way]) for way in ways]) * 1e6
    overruns = int((every > period_us).sum())
    print(f"cycles {cycles}: overruns {overruns} ({overruns / len(every):.3%}), late cycles {late} ({late / cycles:.3%}) "
          f"(goal: under 0.1%)")


if __name__ == "__main__":
    main()
