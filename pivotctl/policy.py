"""Load a trained policy as data, and act with it.

Two forms, one interface (:class:`LearnedPolicy`):

- a run folder or a stable-baselines3 ``.zip`` with its ``run.json``: the network is rebuilt from the
  run file's recorded config and only its weights are read from the zip (``torch.load`` with
  ``weights_only=True``); none of the zip's pickled fields is ever unpickled (:mod:`pivotctl.sb3zip`);
- a folder written by ``pivotctl export``: ``policy.onnx`` run by onnxruntime, with ``policy.json``
  (the contract and the env it was trained in) beside it. Neither torch nor stable-baselines3 is
  imported for it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from pivotctl import caps, runs, sb3zip
from pivotctl.errors import InputError
from pivotctl.rules import OBSERVATION_BOUND

EXPORTED_MODEL = "policy.onnx"
EXPORTED_CONTRACT = "policy.json"
EXPORT_FORMAT = "pivotctl-policy/1"
MAX_CONTRACT_BYTES = caps.POLICY_CONTRACT_BYTES_MAX
MAX_LAYERS, MAX_WIDTH = caps.NETWORK_LAYERS_MAX, caps.NETWORK_WIDTH_MAX


class PolicyError(InputError):
    """A policy that cannot be loaded or that produced an unusable action."""


class ContractError(PolicyError):
    """A policy asked to act in an env whose observation/action contract is not the one it was trained on."""


@dataclass
class LearnedPolicy:
    """A deterministic policy with the run record that says how it was trained.

    ``infer`` maps a float32 batch of observations to actions clipped to [-1, 1]; ``module`` is the
    torch network for a stable-baselines3 policy (None for an exported one).
    """

    run: dict[str, Any]
    path: Path
    infer: Callable[[np.ndarray], np.ndarray] = field(repr=False)
    observation_size: int
    form: str
    """``sb3`` or ``onnx``."""
    module: Any = field(default=None, repr=False)

    @cached_property
    def spec(self) -> runs.EnvSpec:
        """The env the policy was trained on (parsed once: evaluation asks for it per episode batch)."""
        return runs.env_spec(self.run)

    def reset(self, target: float) -> None:
        """Policies are memoryless: nothing to reset."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.act_batch(np.asarray(obs)[None])[0]

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions for a batch of observations; :class:`PolicyError` on a wrong shape, NaN or inf."""
        obs = np.asarray(obs, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.observation_size:
            raise PolicyError(f"the policy {self.path} takes observations of {self.observation_size} values, "
                              f"got shape {obs.shape}")
        if not np.isfinite(obs).all():
            raise PolicyError(f"the policy {self.path} was given a non-finite observation {obs.tolist()}")
        actions = np.asarray(self.infer(obs))
        if actions.shape != (len(obs), 2) or not np.isfinite(actions).all():
            raise PolicyError(f"the policy {self.path} produced {actions.tolist()}, not two finite numbers per observation")
        return actions


def load_policy(path: str | Path, which: str = runs.POLICY) -> LearnedPolicy:
    """The policy at ``path``: a folder from ``pivotctl export`` (or its ``policy.onnx``), a run folder
    (its ``which`` file, the latest policy by default), a policy ``.zip`` with its ``run.json`` beside
    it, or a checkpoint in a run's ``checkpoints/``."""
    path = Path(path)
    if path.is_dir() and (path / EXPORTED_MODEL).exists():
        return load_exported(path)
    if path.name == EXPORTED_MODEL:
        return load_exported(path.parent)
    if path.is_dir():
        run_dir, file = path, path / which
    else:
        run_dir, file = path.parent, path
        if run_dir.name == runs.CHECKPOINTS:
            run_dir = run_dir.parent
    if not file.is_file():
        raise PolicyError(f"no policy at {file} (give a run folder, a policy .zip or an exported folder)")
    run = runs.read_run_file(run_dir)
    runs.env_spec(run)
    return _load_sb3(file, run)


def _load_sb3(file: Path, run: dict[str, Any]) -> LearnedPolicy:
    """Rebuild the run's actor-critic network and read its weights from the zip as tensors alone."""
    size, arch = _observation_size(run, file), _net_arch(run, file)
    try:
        sb3zip.read_data(file)  # a plain-JSON data member, as SB3 writes it; nothing in it is used or unpickled
        state = sb3zip.read_weights(file)
    except sb3zip.ZipError as exc:
        raise PolicyError(f"cannot load policy {file}: {exc}") from None
    import gymnasium as gym
    import torch
    from stable_baselines3.common.policies import ActorCriticPolicy

    torch.set_num_threads(1)  # a per-step call on small MLPs: one thread beats contention
    network = ActorCriticPolicy(gym.spaces.Box(-OBSERVATION_BOUND, OBSERVATION_BOUND, (size,), np.float32),
                                gym.spaces.Box(-1.0, 1.0, (2,), np.float32), lr_schedule=lambda _: 0.0,
                                net_arch={"pi": arch, "vf": arch})
    try:
        network.load_state_dict(state)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise PolicyError(f"the weights in {file} do not fit the network its run file describes "
                          f"({size} observations, layers {arch}): {str(exc).splitlines()[0]}") from None
    network.set_training_mode(False)

    def infer(obs: np.ndarray) -> np.ndarray:
        return network.predict(obs, deterministic=True)[0]

    return LearnedPolicy(run=run, path=file, infer=infer, observation_size=size, form="sb3", module=network)


def _observation_size(run: dict[str, Any], where: Path) -> int:
    size = run.get("contract", {}).get("observation_size") if isinstance(run.get("contract"), dict) else None
    if type(size) is not int or not 0 < size <= 64:
        raise PolicyError(f"the run file beside {where} has no valid observation contract (observation_size {size!r})")
    return size


def _net_arch(run: dict[str, Any], where: Path) -> list[int]:
    arch = run.get("config", {}).get("net_arch") if isinstance(run.get("config"), dict) else None
    if (not isinstance(arch, list) or not 0 < len(arch) <= MAX_LAYERS
            or not all(type(n) is int and 0 < n <= MAX_WIDTH for n in arch)):
        raise PolicyError(f"the run file beside {where} records no usable network (net_arch {arch!r}; at most "
                          f"{MAX_LAYERS} layers of 1-{MAX_WIDTH} units)")
    return arch


def load_exported(folder: Path) -> LearnedPolicy:
    """An exported policy: ``policy.json`` checked, ``policy.onnx`` run by onnxruntime on one thread.

    The model is handed to onnxruntime as bytes, so it cannot pull in external data files, and its
    digest must match the one recorded in ``policy.json``.
    """
    contract_path, model_path = folder / EXPORTED_CONTRACT, folder / EXPORTED_MODEL
    try:
        if contract_path.stat().st_size > MAX_CONTRACT_BYTES or model_path.stat().st_size > sb3zip.MAX_FILE_BYTES:
            raise PolicyError(f"{folder}: {EXPORTED_CONTRACT} or {EXPORTED_MODEL} is too large to be a policy")
        record = json.loads(contract_path.read_text())
        model = model_path.read_bytes()
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise PolicyError(f"{folder} is not a readable exported policy: {exc}") from None
    if not isinstance(record, dict) or record.get("format") != EXPORT_FORMAT:
        raise PolicyError(f"{contract_path} is not a pivotctl policy contract (format {EXPORT_FORMAT!r} expected)")
    onnx_record = record.get("onnx")
    if hashlib.sha256(model).hexdigest() != (onnx_record.get("sha256") if isinstance(onnx_record, dict) else None):
        raise PolicyError(f"{model_path} does not match the digest in {contract_path}")
    run = {"env": record.get("env"), "contract": record.get("contract")}
    size = _observation_size(run, model_path)
    try:
        runs.env_spec(run)
    except runs.RunError as exc:
        raise PolicyError(f"{contract_path}: {exc}") from None
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    options.log_severity_level = 3
    try:
        session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own exception types for a bad model
        raise PolicyError(f"{model_path} is not a model onnxruntime can run: {str(exc).splitlines()[0][:300]}") from None
    inputs, outputs = session.get_inputs(), session.get_outputs()
    if len(inputs) != 1 or inputs[0].shape[1:] != [size] or len(outputs) < 1 or outputs[0].shape[1:] != [2]:
        raise PolicyError(f"{model_path} does not map a batch of {size} observations to 2 actions")
    name = inputs[0].name

    def infer(obs: np.ndarray) -> np.ndarray:
        return session.run(None, {name: obs})[0]

    return LearnedPolicy(run=record, path=model_path, infer=infer, observation_size=size, form="onnx")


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
    if policy.observation_size != requested["observation_size"]:
        raise ContractError(f"{policy.path} takes observations of {policy.observation_size} values, "
                            f"the requested setup gives {requested['observation_size']}; this cannot be ignored")
    return differences
