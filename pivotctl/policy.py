"""Load a trained policy with its run file, and act with it."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3 import PPO

from pivotctl import runs


class PolicyError(ValueError):
    """A policy that cannot be loaded or that produced an unusable action."""


class ContractError(PolicyError):
    """A policy asked to act in an env whose observation/action contract is not the one it was trained on."""


@dataclass
class LearnedPolicy:
    """A PPO policy acting deterministically, with the run file that says how it was trained."""

    model: PPO
    run: dict[str, Any]
    path: Path

    @cached_property
    def spec(self) -> runs.EnvSpec:
        """The env the policy was trained on (parsed once: evaluation asks for it per episode batch)."""
        return runs.env_spec(self.run)

    def reset(self, target: float) -> None:
        """Policies are memoryless: nothing to reset."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.act_batch(obs[None])[0]

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions for a batch of observations; :class:`PolicyError` on NaN or inf."""
        actions, _ = self.model.predict(obs, deterministic=True)
        if not np.isfinite(actions).all():
            raise PolicyError(f"the policy {self.path} produced a non-finite action {actions.tolist()}")
        return actions


def load_policy(path: str | Path, which: str = runs.POLICY) -> LearnedPolicy:
    """The policy at ``path``: a run folder (its ``which`` file, the latest policy by default), a
    policy ``.zip`` with its ``run.json`` beside it, or a checkpoint in a run's ``checkpoints/``."""
    path = Path(path)
    if path.is_dir():
        run_dir, file = path, path / which
    else:
        run_dir, file = path.parent, path
        if run_dir.name == runs.CHECKPOINTS:
            run_dir = run_dir.parent
    if not file.is_file():
        raise PolicyError(f"no policy at {file}")
    run = runs.read_run_file(run_dir)
    runs.env_spec(run)
    try:
        model = PPO.load(file, device="cpu")
    except Exception as exc:  # noqa: BLE001 - any failure to unpickle means a corrupt or foreign file
        raise PolicyError(f"cannot load policy {file}: {type(exc).__name__}: {exc}") from None
    try:
        expected = run["contract"]["observation_size"]
    except (KeyError, TypeError):
        raise PolicyError(f"the run file beside {file} has no observation contract") from None
    if model.observation_space.shape != (expected,):
        raise PolicyError(f"policy {file} takes observations of shape {model.observation_space.shape}, "
                          f"its run file says ({expected},)")
    return LearnedPolicy(model=model, run=run, path=file)


def contract_differences(trained: dict[str, Any], requested: dict[str, Any]) -> list[str]:
    """The entries in which two contracts differ, as ``"key: trained X, requested Y"``."""
    return [f"{key}: trained {trained.get(key)!r}, requested {requested.get(key)!r}"
            for key in dict.fromkeys([*trained, *requested]) if trained.get(key) != requested.get(key)]


def check_contract(policy: LearnedPolicy, spec: runs.EnvSpec, go_on: bool = False) -> list[str]:
    """The differences between ``policy``'s contract and ``spec``'s.

    Raises :class:`ContractError` if there are any, unless ``go_on``; even then, observations of a
    size the policy's network cannot take are refused.
    """
    requested = spec.contract()
    differences = contract_differences(policy.run["contract"], requested)
    if differences and not go_on:
        raise ContractError(f"{policy.path} does not fit the requested setup ({'; '.join(differences)}); "
                            "pass --ignore-contract to go on anyway")
    if policy.model.observation_space.shape != (requested["observation_size"],):
        raise ContractError(f"{policy.path} takes observations of shape {policy.model.observation_space.shape}, "
                            f"the requested setup gives ({requested['observation_size']},); this cannot be ignored")
    return differences
