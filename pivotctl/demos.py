"""Scripted demonstrations, and behaviour cloning of them into a PPO policy before training.

With smoothed setpoints the arm cannot flick the part round, so a policy has to find the narrow
grip window in which the part turns without falling out, and at the same time tilt the arm the
right way; random exploration drops the part or learns to hold it still. Starting PPO from a
policy that imitates the scripted controller gives it that window, and PPO then improves on it.
"""

from __future__ import annotations

import numpy as np
import torch
from stable_baselines3 import PPO

from pivotctl.runs import EnvSpec
from pivotctl.scripted import ScriptedController


def collect(spec: EnvSpec, episodes: int, seed: int, noise: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Observations and scripted actions from ``episodes`` episodes at targets drawn across the range.

    With ``noise`` (standard deviations per action), the env is driven by the scripted action plus
    noise while the clean action is recorded (DART): the demonstrations then also show how to
    recover from the small mistakes an imitating policy makes.
    """
    env = spec.make()
    controller = ScriptedController(env.scene, spec.part)
    rng = np.random.default_rng(seed)
    observations, actions = [], []
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            controller.reset(env.target)
            done = False
            while not done:
                action = controller.act(obs)
                observations.append(obs)
                actions.append(action)
                executed = np.clip(action + rng.normal(0.0, noise), -1.0, 1.0)
                obs, _, terminated, truncated, _ = env.step(executed)
                done = terminated or truncated
    finally:
        env.close()
    return np.array(observations), np.array(actions)


def clone(model: PPO, observations: np.ndarray, actions: np.ndarray, epochs: int = 100, batch_size: int = 512,
          learning_rate: float = 1e-3, seed: int = 0) -> float:
    """Fit the mean action of ``model``'s policy to ``actions`` (mean squared error); the final loss."""
    policy = model.policy
    obs = torch.as_tensor(observations, dtype=torch.float32)
    target = torch.as_tensor(np.clip(actions, -1.0, 1.0), dtype=torch.float32)
    parameters = [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]
    optimizer = torch.optim.Adam(parameters, lr=learning_rate)
    generator = torch.Generator().manual_seed(seed)
    loss = torch.tensor(0.0)
    for _ in range(epochs):
        for batch in torch.randperm(len(obs), generator=generator).split(batch_size):
            latent = policy.mlp_extractor.forward_actor(policy.extract_features(obs[batch], policy.pi_features_extractor))
            loss = torch.nn.functional.mse_loss(policy.action_net(latent), target[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    return float(loss.detach())
