"""Evaluate a policy on a fixed set of targets, many episodes in lockstep.

Stepping the episodes side by side lets a learned policy act on the whole batch of observations at
once, which costs little more than acting on one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from pivotctl.env import PivotEnv
from pivotctl.recording import RolloutTrace, record_env_step
from pivotctl.rollout import RolloutResult

BatchPolicy = Callable[[np.ndarray], np.ndarray]
"""Maps a batch of observations (n, obs_size) to a batch of actions (n, 2)."""


@dataclass(frozen=True)
class Summary:
    """Success rate and error over a set of episodes."""

    episodes: int
    success_rate: float
    drop_rate: float
    mean_abs_error: float
    """Mean |final error| over the episodes, deg."""
    mean_steps_to_success: float | None
    """Mean episode length of the successful episodes, or None if none succeeded."""

    @classmethod
    def of(cls, results: Sequence[RolloutResult]) -> Summary:
        wins = [r.steps for r in results if r.success]
        return cls(
            episodes=len(results),
            success_rate=float(np.mean([r.success for r in results])),
            drop_rate=float(np.mean([r.dropped for r in results])),
            mean_abs_error=float(np.mean([abs(r.final_error) for r in results])),
            mean_steps_to_success=float(np.mean(wins)) if wins else None,
        )


def evaluate(make_env: Callable[[], PivotEnv], policy: BatchPolicy, targets: Sequence[float], runs: int,
             seed: int = 0, trace: Callable[[int], RolloutTrace | None] | None = None) -> list[RolloutResult]:
    """Run ``runs`` episodes per target with ``policy``; episode ``i`` is reset with seed ``seed + i``.

    Results come in the order target-major (all runs of the first target, then the next). ``trace``
    gives the recording of episode ``i``, or None for an episode not to record.
    """
    jobs = [(float(t), seed + i) for i, t in enumerate(t for t in targets for _ in range(runs))]
    envs = [make_env() for _ in jobs]
    traces = [trace(i) if trace else None for i in range(len(jobs))]
    try:
        obs = np.stack([env.reset(seed=s, options={"target": t})[0] for env, (t, s) in zip(envs, jobs, strict=True)])
        for i, env in enumerate(envs):
            record_env_step(traces[i], 0, env)
        returns = np.zeros(len(envs))
        steps = np.zeros(len(envs), dtype=int)
        results: list[RolloutResult | None] = [None] * len(envs)
        active = list(range(len(envs)))
        while active:
            actions = policy(obs[active])
            for action, i in zip(actions, active, strict=True):
                obs[i], reward, terminated, truncated, info = envs[i].step(action)
                returns[i] += reward
                steps[i] += 1
                record_env_step(traces[i], int(steps[i]), envs[i], float(reward))
                if terminated or truncated:
                    results[i] = RolloutResult.at_end(envs[i], info, int(steps[i]), returns[i])
                    if traces[i] is not None:
                        traces[i].close()
            active = [i for i in active if results[i] is None]
    finally:
        for env in envs:
            env.close()
    return [r for r in results if r is not None]
