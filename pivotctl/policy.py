"""Load a trained policy as data, and act with it.

Two forms, one interface (:class:`LearnedPolicy`):

- a run folder or a stable-baselines3 ``.zip`` with its ``run.json``: the network is rebuilt from the
  run file's recorded config and only its weights are read from the zip (``torch.load`` with
  ``weights_only=True``); none of the zip's pickled fields is ever unpickled (:mod:`pivotctl.sb3zip`);
- a folder written by ``pivotctl export``: ``policy.onnx`` run by onnxruntime, with ``policy.json``
  (the contract and the env it was trained in) beside it. The model is parsed as data by the onnx
  package and checked (:func:`check_onnx`: no external data, a bounded graph and bounded tensors)
  before onnxruntime sees it, and runs in an arena of bounded memory. Neither torch nor
  stable-baselines3 is imported for it.

Every file is read as a regular file within its cap (:mod:`pivotctl.files`, :mod:`pivotctl.caps`).
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import re
import reprlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pivotctl import caps, files, interface, runs, sb3zip
from pivotctl.errors import InputError
from pivotctl.interface import OBSERVATION_BOUND

if TYPE_CHECKING:
    import numpy as np  # imported where a policy acts: reading and checking a policy's files needs none

EXPORTED_MODEL = "policy.onnx"
EXPORTED_CONTRACT = "policy.json"
EXPORT_FORMAT = "pivotctl-policy/1"
ONNX_INPUT, ONNX_OUTPUT = "observation", "action"
"""The names of an exported model's one input and one output."""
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
    cancel: Callable[[], None] | None = field(default=None, repr=False)
    """Stops an inference in flight, from another thread (deploy's deadline, :mod:`pivotctl.deadline`); every
    later call fails too. None where the runtime cannot be stopped (torch)."""

    @cached_property
    def spec(self) -> runs.EnvSpec:
        """The env the policy was trained on (parsed once: evaluation asks for it per episode batch)."""
        return runs.env_spec(self.run)

    def reset(self, target: float) -> None:
        """Policies are memoryless: nothing to reset."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        import numpy as np

        return self.act_batch(np.asarray(obs)[None])[0]

    def act_batch(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions for a batch of observations; :class:`PolicyError` on a wrong shape, NaN or inf."""
        import numpy as np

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


@dataclass(frozen=True)
class PolicyFiles:
    """A policy's files as found and read as data (:func:`read_policy`), before torch or onnxruntime is imported:
    what a command checks its options against (the env, the contract) before :func:`open_policy` loads it."""

    path: Path
    """The policy's file: a ``.zip``, or an export's ``policy.onnx``."""
    run: dict[str, Any]
    """The run file, or an export's ``policy.json``."""
    spec: runs.EnvSpec
    """The env the policy was trained on."""
    observation_size: int
    form: str
    """``sb3`` or ``onnx``."""
    net_arch: tuple[int, ...] = ()
    """A ``.zip``'s layers, as its run file records them."""
    model: bytes = field(default=b"", repr=False)
    """An export's ``policy.onnx``, read once: the bytes checked against the digest are the bytes that run."""


def load_policy(path: str | Path, which: str = runs.POLICY) -> LearnedPolicy:
    """The policy at ``path``: a folder from ``pivotctl export`` (or its ``policy.onnx``), a run folder
    (its ``which`` file, the latest policy by default), a policy ``.zip`` with its ``run.json`` beside
    it, or a checkpoint in a run's ``checkpoints/``."""
    return open_policy(read_policy(path, which))


def read_policy(path: str | Path, which: str = runs.POLICY) -> PolicyFiles:
    """The files of the policy at ``path`` (as :func:`load_policy` finds them), read and checked as data: the
    run file or ``policy.json`` with its env and contract, a run file's network, an export's model digest."""
    path = Path(path)
    if path.is_dir() and (path / EXPORTED_MODEL).exists():
        return _read_exported(path)
    if path.name == EXPORTED_MODEL:
        return _read_exported(path.parent)
    forms = "give a run folder, a policy .zip or an exported folder"
    if path.is_dir():
        run_dir, file = path, path / which
    else:
        run_dir, file = path.parent, path
        if run_dir.name == runs.CHECKPOINTS:
            run_dir = run_dir.parent
    if not os.path.lexists(file):
        raise PolicyError(f"no policy at {file} ({forms})")
    if not file.is_file():
        raise PolicyError(f"{file} is not a regular file ({forms})")
    if file.suffix != ".zip":
        raise PolicyError(f"{file} is not a policy ({forms})")
    if not (run_dir / runs.RUN_FILE).is_file():
        raise PolicyError(f"{file} lies in no run folder: {run_dir} has no {runs.RUN_FILE}, which a policy .zip is "
                          "read with; give the .zip in the folder its training wrote")
    run = runs.read_run_file(run_dir)
    spec = runs.env_spec(run)
    return PolicyFiles(path=file, run=run, spec=spec, observation_size=_observation_size(run, file), form="sb3",
                       net_arch=tuple(_net_arch(run, file)))


def open_policy(found: PolicyFiles) -> LearnedPolicy:
    """The policy of :func:`read_policy`'s ``found``, loaded to act: a ``.zip`` by :func:`_load_sb3`, an export by
    :func:`_load_onnx`."""
    return _load_sb3(found) if found.form == "sb3" else _load_onnx(found)


def _load_sb3(found: PolicyFiles) -> LearnedPolicy:
    """Rebuild the run's actor-critic network and read its weights from the zip as tensors alone."""
    file, size, arch = found.path, found.observation_size, list(found.net_arch)
    try:
        sb3zip.read_data(file)  # a plain-JSON data member, as SB3 writes it; nothing in it is used or unpickled
        state = sb3zip.read_weights(file)
    except sb3zip.ZipError as exc:
        raise PolicyError(f"cannot load policy {file}: {exc}") from None
    import gymnasium as gym
    import numpy as np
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

    return LearnedPolicy(run=found.run, path=file, infer=infer, observation_size=size, form="sb3", module=network)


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

    Both are read as regular files within their caps; the model's digest must match the one recorded
    in ``policy.json`` (:func:`_read_exported`), the model must pass :func:`check_onnx` before onnxruntime
    sees it, and it must take ``observation`` float32 [N, size] to ``action`` float32 [N, 2] (the one
    signature check of eval, rollout and deploy; :func:`_load_onnx`).
    """
    return _load_onnx(_read_exported(folder))


def _read_exported(folder: Path) -> PolicyFiles:
    """An export's ``policy.json`` and ``policy.onnx``, read within their caps; its format, digest and env checked."""
    contract_path, model_path = folder / EXPORTED_CONTRACT, folder / EXPORTED_MODEL
    record = files.read_json(contract_path, MAX_CONTRACT_BYTES, "exported policy", PolicyError)
    model = files.read_bytes(model_path, sb3zip.MAX_FILE_BYTES, "exported model", PolicyError)
    if not isinstance(record, dict) or record.get("format") != EXPORT_FORMAT:
        raise PolicyError(f"{contract_path} is not a pivotctl policy contract (format {EXPORT_FORMAT!r} expected)")
    onnx_record = record.get("onnx")
    if not isinstance(onnx_record, dict) or not isinstance(onnx_record.get("sha256"), str):
        raise PolicyError(f"{contract_path} gives no onnx.sha256, the digest of {model_path.name}: export the policy again")
    if hashlib.sha256(model).hexdigest() != onnx_record["sha256"]:
        raise PolicyError(f"{model_path} does not match the digest in {contract_path}")
    run = {"env": record.get("env"), "contract": record.get("contract")}
    size = _observation_size(run, model_path)
    try:
        spec = runs.env_spec(run)
    except runs.RunError as exc:
        raise PolicyError(f"{contract_path}: {exc}") from None
    _check_description(record, spec, contract_path)
    return PolicyFiles(path=model_path, run=record, spec=spec, observation_size=size, form="onnx", model=model)


def _check_description(record: dict[str, Any], spec: runs.EnvSpec, contract_path: Path) -> None:
    """Refuse a ``policy.json`` whose words for a program outside pivotctl (the layouts of the observation and
    the action, the smoothing, the model's file and tensor names) are not what its env makes them: a reader
    that feeds the model by them would feed it otherwise than pivotctl does."""
    expected = {"observation_layout": interface.observation_layout(spec.observation),
                "action_layout": interface.action_layout(spec.actuator, spec.scene.arm.joint_limit_deg),
                "smoothing": spec.smoothing}
    for key, value in expected.items():
        if record.get(key) != value:
            raise PolicyError(f"{contract_path}: {key} does not describe the policy's env (export it again)")
    onnx_record = record["onnx"]
    for key, value in (("file", EXPORTED_MODEL), ("input", ONNX_INPUT), ("output", ONNX_OUTPUT)):
        if onnx_record.get(key) != value:
            raise PolicyError(f"{contract_path}: onnx.{key} must be {value!r}, got {reprlib.repr(onnx_record.get(key))}")


def _load_onnx(found: PolicyFiles) -> LearnedPolicy:
    """An export's model checked (:func:`check_onnx`) and run by onnxruntime on one thread, its signature checked."""
    model, model_path, size = found.model, found.path, found.observation_size
    check_onnx(model, model_path)
    session = _session(model, model_path)
    _check_signature(session, size, model_path)

    run_options = _onnxruntime().RunOptions()
    run_options.log_severity_level = 4  # fatal only: a cancelled run logs an error line of its own

    def infer(obs: np.ndarray) -> np.ndarray:
        try:
            return session.run([ONNX_OUTPUT], {ONNX_INPUT: obs}, run_options)[0]
        except Exception as exc:  # noqa: BLE001 - onnxruntime's own types: a refused allocation, a failing node
            raise PolicyError(f"the policy {model_path} failed to act: {_first_line(exc)}") from None

    def cancel() -> None:
        run_options.terminate = True  # checked between the graph's nodes, a Loop's iterations included

    return LearnedPolicy(run=found.run, path=model_path, infer=infer, observation_size=size, form="onnx", cancel=cancel)


def check_onnx(model: bytes, where: Path) -> None:
    """Refuse an ONNX model, parsed as data by the onnx package, that onnxruntime should not be given.

    - a tensor that keeps its data in an external file (an initializer, a Constant node's value or
      any tensor attribute, a sparse tensor's values or indices, in the graph, the subgraphs of If,
      Loop and Scan, or a function): onnxruntime would read it from the working folder, outside the
      digest, so that swapping that file would change the actions;
    - more than :data:`pivotctl.caps.ONNX_NODES_MAX` nodes, subgraphs and functions counted;
    - a tensor whose size is known before it runs (its declared dims, or those ONNX shape inference
      finds, with constants propagated) of more than :data:`pivotctl.caps.ONNX_TENSOR_ELEMENTS_MAX`
      elements; a free dimension counts as 1. What only a run can size is bounded by the memory cap
      of the session (:func:`_session`).
    """
    import onnx
    from google.protobuf.message import DecodeError

    try:
        proto = onnx.load_model_from_string(model)
    except (DecodeError, ValueError, RuntimeError) as exc:
        raise PolicyError(f"{where} is not a model onnxruntime can run: not ONNX ({_first_line(exc)})") from None
    nodes = 0
    for graph in _graphs(proto):
        nodes += len(graph.node)
        if nodes > caps.ONNX_NODES_MAX:
            raise PolicyError(f"{where} has more than {caps.ONNX_NODES_MAX:,} nodes; not an exported policy")
    for tensor in _tensors(proto):
        if tensor.data_location == onnx.TensorProto.EXTERNAL or len(tensor.external_data):
            location = next((entry.value for entry in tensor.external_data if entry.key == "location"), "?")
            raise PolicyError(f"{where}: tensor {tensor.name[:80]!r} keeps its data in an external file "
                              f"({location[:80]!r}); external data is never read, an exported policy holds its weights")
        _check_elements(where, f"tensor {tensor.name[:80]!r}", tensor.dims)
    try:
        inferred = onnx.shape_inference.infer_shapes(proto, check_type=False, strict_mode=False, data_prop=True)
    except (onnx.shape_inference.InferenceError, ValueError, RuntimeError) as exc:
        raise PolicyError(f"{where} is not a model onnxruntime can run: {_first_line(exc)}") from None
    for graph in _graphs(inferred):
        if isinstance(graph, onnx.GraphProto):
            for value in (*graph.input, *graph.output, *graph.value_info):
                dims = value.type.tensor_type.shape.dim
                _check_elements(where, f"value {value.name[:80]!r}", [d.dim_value for d in dims if d.HasField("dim_value")])


def _graphs(proto: Any) -> Iterator[Any]:
    """Every graph and function of an ONNX model: the main graph, its functions and training graphs, and
    every subgraph (If, Loop, Scan attributes) of any of these, however deep."""
    todo = [proto.graph, *proto.functions,
            *(graph for info in proto.training_info for graph in (info.initialization, info.algorithm))]
    while todo:
        graph = todo.pop()
        yield graph
        for node in graph.node:
            for attribute in node.attribute:
                if attribute.HasField("g"):
                    todo.append(attribute.g)
                todo.extend(attribute.graphs)


def _tensors(proto: Any) -> Iterator[Any]:
    """Every tensor an ONNX model holds: initializers, the values and indices of sparse ones, and the
    tensor attributes of every node (a Constant's value among them) and of functions' defaults."""
    for graph in _graphs(proto):
        attributes = [attribute for node in graph.node for attribute in node.attribute]
        if hasattr(graph, "initializer"):
            yield from graph.initializer
            for sparse in graph.sparse_initializer:
                yield from (sparse.values, sparse.indices)
        else:
            attributes.extend(graph.attribute_proto)
        for attribute in attributes:
            if attribute.HasField("t"):
                yield attribute.t
            yield from attribute.tensors
            for sparse in (*([attribute.sparse_tensor] if attribute.HasField("sparse_tensor") else []),
                           *attribute.sparse_tensors):
                yield from (sparse.values, sparse.indices)


def _check_elements(where: Path, what: str, dims: Any) -> None:
    """Refuse a tensor whose known dims hold more than :data:`pivotctl.caps.ONNX_TENSOR_ELEMENTS_MAX` elements."""
    elements = math.prod(max(int(d), 1) for d in dims)
    if elements > caps.ONNX_TENSOR_ELEMENTS_MAX:
        raise PolicyError(f"{where}: {what} has {elements:.3g} elements, more than the "
                          f"{caps.ONNX_TENSOR_ELEMENTS_MAX:,} a policy's tensor may")


@functools.cache
def _onnxruntime() -> Any:
    """onnxruntime, set up once per process: its log silenced (a refusal is one line, pivotctl's), and
    one CPU arena for every session, which allocates at most :data:`pivotctl.caps.ONNX_MEMORY_BYTES_MAX`
    (an allocation past it fails the call that asked for it, not the machine). Its telemetry is off: left
    on, it writes a device id and an event store under ``~/.cache`` at every session."""
    os.environ["ORT_DISABLE_TELEMETRY"] = "1"  # read as the module loads
    import onnxruntime as ort

    ort.set_default_logger_severity(4)  # fatal only: warnings and errors come back as exceptions
    memory = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
    ort.create_and_register_allocator(memory, ort.OrtArenaCfg({"max_mem": caps.ONNX_MEMORY_BYTES_MAX,
                                                               "arena_extend_strategy": 1}))  # as requested
    return ort


def _session(model: bytes, where: Path) -> Any:
    """An onnxruntime session of ``model`` (bytes: nothing is read beside it) on one thread, in the
    shared capped arena, its log silenced."""
    ort = _onnxruntime()
    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    options.log_severity_level = 4
    options.add_session_config_entry("session.use_env_allocators", "1")
    try:
        return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own exception types for a bad model
        raise PolicyError(f"{where} is not a model onnxruntime can run: {_first_line(exc)}") from None


def _check_signature(session: Any, size: int, where: Path) -> None:
    """Refuse a model that does not take ``observation`` float32 [N, size] to ``action`` float32 [N, 2]."""
    def fits(args: list[Any], name: str, width: int) -> bool:
        return (len(args) == 1 and args[0].name == name and args[0].type == "tensor(float)"
                and len(args[0].shape) == 2 and not isinstance(args[0].shape[0], int) and args[0].shape[1] == width)

    inputs, outputs = session.get_inputs(), session.get_outputs()
    if not (fits(inputs, ONNX_INPUT, size) and fits(outputs, ONNX_OUTPUT, 2)):
        found = "; ".join(f"{kind} {a.name[:40]!r} {a.type} {a.shape}"
                          for kind, args in (("input", inputs), ("output", outputs)) for a in args[:4])
        raise PolicyError(f"{where} does not map a batch of observations to actions as a policy must (input "
                          f"{ONNX_INPUT!r} float32 [N, {size}], output {ONNX_OUTPUT!r} float32 [N, 2]); it has {found}")


def _first_line(exc: BaseException) -> str:
    """The first line of an exception's message, at most 300 characters (onnxruntime's run on), without
    the source location onnxruntime puts before its reason."""
    line = (str(exc).splitlines() or [type(exc).__name__])[0]
    return re.sub(r"/onnxruntime_src/\S+:\d+ .*?\(.*?\)\s*", "", line)[:300]


def contract_differences(trained: dict[str, Any], requested: dict[str, Any]) -> list[str]:
    """The entries in which two contracts differ, as ``"key: trained X, requested Y"``, each key and value cut
    short (a contract comes from a file, whose values may run to any length), at most eight of them."""
    keys = [key for key in dict.fromkeys([*trained, *requested]) if trained.get(key) != requested.get(key)]
    listed = [f"{reprlib.repr(key)[1:-1] if isinstance(key, str) else reprlib.repr(key)}: trained "
              f"{reprlib.repr(trained.get(key))}, requested {reprlib.repr(requested.get(key))}" for key in keys[:8]]
    return listed + ([f"and {len(keys) - 8} more"] if len(keys) > 8 else [])


def check_contract(policy: LearnedPolicy | PolicyFiles, spec: runs.EnvSpec, go_on: bool = False) -> list[str]:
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
