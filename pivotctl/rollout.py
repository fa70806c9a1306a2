"""Run one episode of the pivoting task with a controller and summarize it."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Protocol

import numpy as np

from pivotctl.env import PivotEnv
from pivotctl.recording import RolloutTrace, record_env_step


class Controller(Protocol):
    """Anything that pivots: a scripted controller or a wrapped learned policy."""

    def reset(self, target: float) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class RolloutResult:
    """The outcome of one episode."""

    target: float
    """Target angle, deg."""
    final_error: float
    """theta_part - theta_tgt at the end, deg."""
    steps: int
    """Control steps taken."""
    success: bool
    """The zone was held for the hold time."""
    dropped: bool
    """The part left the grasp."""
    episode_return: float
    """Sum of the rewards."""
    time_to_success: float | None
    """Simulated seconds until the hold was complete, or None."""

    @classmethod
    def at_end(cls, env: PivotEnv, info: dict, steps: int, episode_return: float) -> RolloutResult:
        """The result of the episode that just ended on ``env`` with the final ``info``."""
        return cls(
            target=env.target,
            final_error=float(info["error"]),
            steps=steps,
            success=bool(info["success"]),
            dropped=bool(info["dropped"]),
            episode_return=float(episode_return),
            time_to_success=steps * env.scene.sim.control_dt if info["success"] else None,
        )

    def as_dict(self) -> dict:
        return asdict(self)


def rollout(env: PivotEnv, controller: Controller, target: float, seed: int | None = None,
            trace: RolloutTrace | None = None) -> RolloutResult:
    """Run ``controller`` on ``env`` for one episode towards ``target`` (deg), recorded to ``trace`` if given."""
    obs, info = env.reset(seed=seed, options={"target": target})
    controller.reset(env.target)
    record_env_step(trace, 0, env)
    total, steps, done = 0.0, 0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(controller.act(obs))
        total += float(reward)
        steps += 1
        record_env_step(trace, steps, env, float(reward))
        done = terminated or truncated
    if trace is not None:
        trace.close()
    return RolloutResult.at_end(env, info, steps, total)
