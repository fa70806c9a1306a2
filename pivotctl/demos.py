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

from pivotctl import interface
from pivotctl.runs import EnvSpec
from pivotctl.scripted import ScriptedController
from pivotctl.tunings import Tuning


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


def command_noise(mode: str, std: tuple[float, float]) -> np.ndarray | None:
    """Noise per element of ``mode``'s observation: ``std`` (arm, grip) on the action last sent, 0 elsewhere;
    None if ``mode`` has no such elements or ``std`` is zero.

    The teacher's grip stays constant for many steps at a time, so in its demonstrations the grip last
    sent predicts the next one almost exactly, and a clone learns to copy it: where its output then
    differs a little from its input, the difference feeds back, and the grip jumped between open and
    half closed every few steps from the first step of an episode (drops at targets of +-1..3 deg).
    The teacher itself never reads that input, so noise on it leaves its labels right.
    """
    names = [field["name"] for field in interface.observation_layout(mode)]
    if "grip_command" not in names or not any(std):
        return None
    noise = np.zeros(len(names), dtype=np.float32)
    noise[names.index("arm_command")], noise[names.index("grip_command")] = std
    return noise


class Imitation:
    """Regression of a PPO policy's mean action onto demonstrated actions (mean squared error).

    :meth:`fit` clones the demonstrations before PPO starts; :meth:`steps` takes a few minibatch steps
    between PPO updates, which keeps PPO from drifting away from what it imitated (the demonstration
    term of DAPG, Rajeswaran et al. 2018, applied as separate steps).

    With ``grip_expectile`` above 0.5 the grip's squared error is expectile regression (Newey and
    Powell 1987): a clone looser than the teacher costs ``grip_expectile / (1 - grip_expectile)`` times
    what an equally tighter one does, so that where it cannot follow the teacher (the step from a loose
    grip to the clamp) it errs on the side that slows the part rather than the one that drops it.
    At 0.5 the loss is the plain mean squared error.

    ``observation_noise`` (a standard deviation per observation element) is added to each minibatch's
    observations, not to the actions they are labelled with: on the action last sent it breaks the
    shortcut of copying it (:func:`command_noise`).
    """

    def __init__(self, model: PPO, observations: np.ndarray, actions: np.ndarray, learning_rate: float = 1e-3,
                 seed: int = 0, grip_expectile: float = 0.5, observation_noise: np.ndarray | None = None) -> None:
        if not 0.0 < grip_expectile < 1.0:
            raise ValueError(f"the grip's expectile must lie strictly between 0 and 1, not {grip_expectile}")
        self.policy = model.policy
        self.observations = torch.as_tensor(observations, dtype=torch.float32)
        self.actions = torch.as_tensor(np.clip(actions, -1.0, 1.0), dtype=torch.float32)
        self.grip_expectile = grip_expectile
        self.observation_noise = None if observation_noise is None else torch.as_tensor(observation_noise,
                                                                                         dtype=torch.float32)
        parameters = [*self.policy.mlp_extractor.policy_net.parameters(), *self.policy.action_net.parameters()]
        self.optimizer = torch.optim.Adam(parameters, lr=learning_rate)
        self.generator = torch.Generator().manual_seed(seed)

    def loss(self, predicted: torch.Tensor, wanted: torch.Tensor) -> torch.Tensor:
        """Mean squared error of ``[arm, grip]`` actions, the grip's weighted by the side it errs on."""
        residual = wanted - predicted
        weight = torch.ones_like(residual)
        looser = residual[:, 1] > 0  # the grip action grows as the fingers close
        weight[:, 1] = torch.where(looser, 2.0 * self.grip_expectile, 2.0 * (1.0 - self.grip_expectile))
        return (weight * residual ** 2).mean()

    def _step(self, batch: torch.Tensor) -> float:
        policy, observations = self.policy, self.observations[batch]
        if self.observation_noise is not None:
            observations = observations + torch.randn(observations.shape, generator=self.generator) * self.observation_noise
        latent = policy.mlp_extractor.forward_actor(policy.extract_features(observations, policy.pi_features_extractor))
        loss = self.loss(policy.action_net(latent), self.actions[batch])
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

