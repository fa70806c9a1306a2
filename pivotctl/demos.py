"""Scripted demonstrations, and behaviour cloning of them into a PPO policy before training.

With smoothed setpoints the arm cannot flick the part round, so a policy has to find the narrow
grip window in which the part turns without falling out, and at the same time tilt the arm the
right way; random exploration drops the part or learns to hold it still. Starting PPO from a
policy that imitates the scripted controller gives it that window, and PPO then improves on it.
In randomized cells the same start, with imitation steps between the PPO updates, gives one policy
for many parts (the ``randomized`` preset).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np
import torch
from stable_baselines3 import PPO

from pivotctl.runs import EnvSpec
from pivotctl.scripted import ScriptedController, Tuning


def collect(spec: EnvSpec, episodes: int, seed: int, noise: tuple[float, float] = (0.0, 0.0),
            backends: Sequence[str] | None = None, tuning: Tuning | None = None, successes_only: bool = False,
            on_episode: Callable[[], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Observations and scripted actions from ``episodes`` episodes at targets drawn across the range.

    The episodes run in the cells training draws (a part, frictions and gains per episode if the scene
    randomizes), and the controller loosens the grip for the part each one holds. With ``backends``,
    episode ``i`` runs on ``backends[i % len(backends)]``, as the training envs take them in turn.

    With ``noise`` (standard deviations per action), the env is driven by the scripted action plus
    noise while the clean action is recorded (DART): the demonstrations then also show how to
    recover from the small mistakes an imitating policy makes. ``on_episode`` is called after each
    episode (a progress bar). With ``successes_only``, the episodes in which the teacher itself fails
    (it drops the part, or time runs out) are left out: a part stuck at the joint limit until the
    episode's 4000 steps run out would otherwise fill much of the data with one state.
    """
    names = tuple(backends or (spec.backend,))
    envs = [dataclasses.replace(spec, backend=name).make(randomize=True) for name in names]
    rng = np.random.default_rng(seed)
    observations, actions = [], []
    try:
        for i in range(episodes):
            env = envs[i % len(envs)]
            obs, _ = env.reset(seed=seed + i)
            controller = ScriptedController.for_env(env, tuning=tuning)
            controller.reset(env.target)
            done, seen, taken = False, [], []
            while not done:
                action = controller.act(obs)
                seen.append(obs)
                taken.append(action)
                executed = np.clip(action + rng.normal(0.0, noise), -1.0, 1.0)
                obs, _, terminated, truncated, info = env.step(executed)
                done = terminated or truncated
            if info["success"] or not successes_only:
                observations += seen
                actions += taken
            if on_episode is not None:
                on_episode()
    finally:
        for env in envs:
            env.close()
    return np.array(observations), np.array(actions)


class Imitation:
    """Regression of a PPO policy's mean action onto demonstrated actions (mean squared error).

    :meth:`fit` clones the demonstrations before PPO starts; :meth:`steps` takes a few minibatch steps
    between PPO updates, which keeps PPO from drifting away from what it imitated (the demonstration
    term of DAPG, Rajeswaran et al. 2018, applied as separate steps).
    """

    def __init__(self, model: PPO, observations: np.ndarray, actions: np.ndarray, learning_rate: float = 1e-3,
                 seed: int = 0) -> None:
        self.policy = model.policy
        self.observations = torch.as_tensor(observations, dtype=torch.float32)
        self.actions = torch.as_tensor(np.clip(actions, -1.0, 1.0), dtype=torch.float32)
        parameters = [*self.policy.mlp_extractor.policy_net.parameters(), *self.policy.action_net.parameters()]
        self.optimizer = torch.optim.Adam(parameters, lr=learning_rate)
        self.generator = torch.Generator().manual_seed(seed)

    def _step(self, batch: torch.Tensor) -> float:
        policy = self.policy
        latent = policy.mlp_extractor.forward_actor(policy.extract_features(self.observations[batch],
                                                                            policy.pi_features_extractor))
        loss = torch.nn.functional.mse_loss(policy.action_net(latent), self.actions[batch])
        self.optimizer.zero_grad()
        loss.backward()
        self.optimizer.step()
        return float(loss.detach())

    def fit(self, epochs: int = 100, batch_size: int = 512, on_epoch: Callable[[], None] | None = None) -> float:
        """``epochs`` passes over the demonstrations in shuffled minibatches; the last minibatch's loss.
        ``on_epoch`` is called after each pass (a progress bar)."""
        loss = 0.0
        for _ in range(epochs):
            for batch in torch.randperm(len(self.actions), generator=self.generator).split(batch_size):
                loss = self._step(batch)
            if on_epoch is not None:
                on_epoch()
        return loss

    def steps(self, n: int, batch_size: int = 512) -> float:
        """``n`` steps on minibatches drawn at random; the last one's loss."""
        loss = 0.0
        for _ in range(n):
            loss = self._step(torch.randint(len(self.actions), (batch_size,), generator=self.generator))
        return loss

