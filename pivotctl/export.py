"""``pivotctl export``: a trained policy as a self-contained folder that runs without torch.

    export/
      policy.onnx   the deterministic action, clipped to [-1, 1] as the env clips it, for a batch
                    of observations (input ``observation`` [N, size], output ``action`` [N, 2])
      policy.json   the contract (observation mode, size and scales, action meaning, actuator,
                    control and physics step, smoothing limits), the env it was trained in, the
                    trained parts and a digest of the scene, versions, the evaluation summary, and
                    the digests of the model and of the zip it came from
      NOTE.md       what the folder is and how to use it

The graph follows stable-baselines3's export guide: ``policy(obs, deterministic=True)`` wrapped in an
``nn.Module`` and handed to ``torch.onnx.export``; the clip is in the wrapper, since the graph alone
gives the unclipped mean. Before anything is written, onnxruntime's actions are compared with
stable-baselines3's on :data:`CHECK_OBSERVATIONS` observations, and the export is refused if any differs
by more than :data:`TOLERANCE`. The folder is written beside its place and then swapped in
(:func:`pivotctl.folders.swap_in`): an export there before is replaced whole, or, if writing fails, kept whole.
Which ``--out`` may be replaced is the command's check (:func:`pivotctl.commands.export.check_out`):
without ``--force``, none; with it, only a folder that is itself an export (:func:`not_an_export`).
That check is made again at the moment of the swap, on what is there then: a folder that appeared at
``--out`` meanwhile is never written over, and an export to which a file was added meanwhile is put
back as it is, the file with it. One export writes an ``--out`` at a time: it holds
:func:`export_lock`, a lock file beside the folder (not in it, which holds only the export), from
before it writes until the swap is done.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import shutil
import stat
import tempfile
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pivotctl import caps, files, interface, runs
from pivotctl.folders import Changed, missing_folders, remove_made, swap_in
from pivotctl.policy import (
    EXPORT_FORMAT,
    EXPORTED_CONTRACT,
    EXPORTED_MODEL,
    ONNX_INPUT,
    ONNX_OUTPUT,
    LearnedPolicy,
    PolicyError,
    PolicyFiles,
    contract_differences,
    load_exported,
)

if TYPE_CHECKING:
    import numpy as np

CHECK_OBSERVATIONS = 10_000
"""Observations on which an export is checked against stable-baselines3."""
TOLERANCE = 1e-5
"""Largest difference between the exported and the original action allowed."""
NOTE = "NOTE.md"
EXPORTED_FILES = (EXPORTED_MODEL, EXPORTED_CONTRACT, NOTE)
"""Everything an export folder holds."""
SUMMARY = "eval_summary.json"


class ExportError(PolicyError):
    """A policy that cannot be exported as asked."""


def not_an_export(folder: Path) -> str | None:
    """Why ``--force`` may not replace the folder ``folder``, or None if it may: it holds exactly what
    export writes (:data:`EXPORTED_FILES`, all of them, each a regular file, nothing else) and its
    ``policy.json`` reads, within :data:`pivotctl.caps.POLICY_CONTRACT_BYTES_MAX`, as an export's
    contract (a JSON object of format :data:`EXPORT_FORMAT`). An empty folder holds nothing to lose: None.
    """
    try:
        if not stat.S_ISDIR(os.lstat(folder).st_mode):
            return "is not a folder"
        entries = {entry.name: entry.is_file(follow_symlinks=False) for entry in os.scandir(folder)}
    except OSError as exc:
        return f"cannot be read ({exc.strerror or exc})"
    if not entries:
        return None
    foreign = sorted(name for name, regular in entries.items() if name not in EXPORTED_FILES or not regular)
    if foreign:
        return f"holds files export does not write ({', '.join(foreign[:5])}{', ...' if len(foreign) > 5 else ''})"
    missing = [name for name in EXPORTED_FILES if name not in entries]
    if missing:
        return f"lacks {', '.join(missing)} of the files an export holds: it is not an export"
    contract = folder / EXPORTED_CONTRACT
    try:
        record = files.read_json(contract, caps.POLICY_CONTRACT_BYTES_MAX, "export contract", ExportError)
    except ExportError as exc:
        return f"holds a {EXPORTED_CONTRACT} that is not an export's contract ({exc})"
    if not isinstance(record, dict) or record.get("format") != EXPORT_FORMAT:
        return f"holds a {EXPORTED_CONTRACT} that is not an export's contract (no format {EXPORT_FORMAT!r})"
    return None


def export_lock(out: Path) -> runs.RunLock:
    """The lock that the one export writing ``out`` holds: :class:`pivotctl.runs.RunLock` on
    ``.NAME.lock`` beside it (its folder must exist), removed by its holder before it is released."""
    return runs.RunLock(out.parent, f".{out.name}.lock")


def check_observations(size: int, count: int = CHECK_OBSERVATIONS, seed: int = 0) -> np.ndarray:
    """Observations to compare two forms of a policy on: half of order one, as the task gives them,
    half spread over the whole clipped range (where tanh units saturate)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    bound = interface.OBSERVATION_BOUND
    typical = np.clip(rng.normal(0.0, 1.0, (count // 2, size)), -bound, bound)
    wide = rng.uniform(-bound, bound, (count - count // 2, size))
    return np.concatenate([typical, wide]).astype(np.float32)


def export_evaluation(policy: LearnedPolicy | PolicyFiles) -> dict[str, Any] | None:
    """The run's evaluation that an export of ``policy`` records (:func:`_evaluation`), once a policy that cannot
    be exported is refused: one exported already, or one whose run file's env breaks the contract it was trained
    under. All of it is read as data: ``pivotctl export`` asks it of the policy's files before torch loads."""
    if policy.form != "sb3":
        raise ExportError(f"{policy.path} is already an exported policy")
    differences = contract_differences(policy.run["contract"], policy.spec.contract())
    if differences:  # policy.json would describe a policy other than the network it holds
        raise ExportError(f"{policy.path}: its run file's env breaks the contract the policy was trained under "
                          f"({'; '.join(differences)}); nothing exported")
    return _evaluation(policy.path.parent)  # the run's logs, refused before anything is made


def export_policy(policy: LearnedPolicy, out: Path, force: bool = False) -> dict[str, Any]:
    """Write ``policy`` (a stable-baselines3 one) as an exported folder at ``out``; its ``policy.json`` record.

    ``out`` (checked by the command) must be free when the new folder is moved there or, with
    ``force``, hold an export (:func:`not_an_export`), checked again as it is at that moment; anything
    else there is kept as it is and the export refused. One export at a time writes ``out``: a second
    one, while :func:`export_lock` is held, is refused.
    """
    evaluation = export_evaluation(policy)
    made = missing_folders(out.parent)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        remove_made(made)
        raise ExportError(f"cannot write to {out.parent}: {exc.strerror or exc}") from None
    lock = export_lock(out)
    made_lock = not os.path.lexists(lock.path)
    try:
        with lock:
            try:
                return _export_locked(policy, out, force, evaluation)
            finally:
                if made_lock or lock.took_over is not None:  # ours, or a killed export's: never a file of the user's
                    with contextlib.suppress(OSError):  # removed while held: a waiter that opened it locks it again
                        lock.path.unlink()
    except runs.LockBusy as exc:
        holder = "another process" if exc.holder is None else f"process {exc.holder}"
        raise ExportError(f"--out {out} is being written by another export ({holder} holds {lock.path}); "
                          "nothing exported") from None
    finally:
        remove_made(made)  # each only if empty: after a successful export, out.parent holds it


def _export_locked(policy: LearnedPolicy, out: Path, force: bool, evaluation: dict[str, Any] | None) -> dict[str, Any]:
    try:
        staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    except OSError as exc:
        raise ExportError(f"cannot write to {out.parent}: {exc.strerror or exc}") from None
    written = False
    try:
        model = staging / EXPORTED_MODEL
        _write_onnx(policy, model)
        record = _record(policy, model, evaluation)
        (staging / EXPORTED_CONTRACT).write_text(json.dumps(record, indent=2))
        exported = load_exported(staging)
        observations = check_observations(policy.observation_size)
        worst = float(abs(exported.act_batch(observations) - policy.act_batch(observations)).max())
        if not worst <= TOLERANCE:
            raise ExportError(f"the exported actions differ from the original ones by up to {worst:.3g} "
                              f"(tolerance {TOLERANCE:g}); nothing written")
        record["check"] = {"observations": len(observations), "max_abs_difference": worst, "tolerance": TOLERANCE}
        (staging / EXPORTED_CONTRACT).write_text(json.dumps(record, indent=2))
        (staging / NOTE).write_text(_note(record))
        staging.chmod(0o755)  # mkdtemp's folder is private; an exported policy is for sharing
        swap_in(staging, out, _still_an_export if force else None, old=EXPORTED_FILES)
        written = True
    except Changed as exc:
        raise ExportError(str(exc)) from None
    except OSError as exc:
        raise ExportError(f"cannot write {out}: {exc.strerror or exc}") from None
    finally:
        if not written:  # the staging folder is this call's own (mkdtemp): nothing else is in it
            shutil.rmtree(staging, ignore_errors=True)
    return record


def _still_an_export(aside: Path) -> str | None:
    """Why the export that ``--force`` replaces, as it is at the swap (moved aside), may no longer be replaced."""
    why = not_an_export(aside)
    return None if why is None else (f"changed while the export was being written: it now {why}; it was put "
                                     "back as it was, nothing exported")


def _deterministic(policy: Any) -> Any:
    """SB3's export guide: an ``nn.Module`` giving the policy's deterministic action, then the clip the env applies.

    The deterministic action of SB3's Gaussian policy is its mean, ``action_net`` of the actor's latent;
    it is taken directly, since building the ``Normal`` distribution (whose argument checks branch on
    data) cannot be traced by ``torch.export``.
    """
    import torch

    class Deterministic(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.policy = policy

        def forward(self, observation: torch.Tensor) -> torch.Tensor:
            features = self.policy.extract_features(observation, self.policy.pi_features_extractor)
            mean = self.policy.action_net(self.policy.mlp_extractor.forward_actor(features))
            return torch.clamp(mean, -1.0, 1.0)

    return Deterministic().eval()


def _write_onnx(policy: LearnedPolicy, path: Path) -> None:
    import torch

    module = _deterministic(policy.module)
    example = torch.zeros((1, policy.observation_size), dtype=torch.float32)
    batch = torch.export.Dim("batch", min=1, max=1_000_000)
    for name in ("torch.onnx", "torch._dynamo", "torch.export", "onnxscript"):
        logging.getLogger(name).setLevel(logging.ERROR)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, (example,), str(path), input_names=[ONNX_INPUT], output_names=[ONNX_OUTPUT],
                          dynamic_shapes=({0: batch},), dynamo=True, external_data=False, verbose=False,
                          report=False)


def _digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def scene_digest(scene: dict[str, Any]) -> str:
    """SHA-256 of a scene description in canonical JSON: equal digests, equal cells."""
    return _digest(json.dumps(scene, sort_keys=True, separators=(",", ":")).encode())


def _record(policy: LearnedPolicy, model: Path, evaluation: dict[str, Any] | None) -> dict[str, Any]:
    run, spec = policy.run, policy.spec
    config = run.get("config", {})
    scene = spec.scene
    return {
        "format": EXPORT_FORMAT,
        "contract": run["contract"],
        "observation_layout": interface.observation_layout(spec.observation),
        "action_layout": interface.action_layout(spec.actuator, scene.arm.joint_limit_deg),
        "smoothing": spec.smoothing,
        "env": run["env"],
        "trained": {"part": spec.part, "backends": config.get("train_backends") or [spec.backend],
                    "randomized_cells": scene.randomize.active,
                    "evaluated_parts": config.get("eval_parts") or [spec.part], "preset": run.get("preset"),
                    "seed": run.get("seed"), "steps": run.get("steps_done"), "command": run.get("command")},
        "scene_sha256": scene_digest(run["env"]["scene"]),
        "versions": {"trained_with": run.get("versions"), "exported_with": runs.versions()},
        "evaluation": evaluation,
        "onnx": {"file": EXPORTED_MODEL, "sha256": _digest(model.read_bytes()), "input": ONNX_INPUT,
                 "output": ONNX_OUTPUT, "runtime": "onnxruntime"},
        "source": {"file": str(policy.path),
                   "sha256": _digest(files.read_bytes(policy.path, caps.POLICY_FILE_BYTES_MAX, "policy file", ExportError))},
    }


def _evaluation(run_dir: Path) -> dict[str, Any] | None:
    """The run's evaluation: its latest periodic evaluation and, if present, its eval summary's overall figures.

    Both files are read within :data:`pivotctl.caps.EVALUATION_LOG_BYTES_MAX`; a log that is not one,
    or a summary that is not a table of figures (numbers, strings, and tables of them), is refused.
    """
    found: dict[str, Any] = {}
    log = run_dir / runs.EVALUATIONS
    if os.path.lexists(log):
        header, *rows = runs.log_rows(log)
        if rows:
            found["latest_periodic"] = {k: _number(v) for k, v in zip(header, rows[-1], strict=True)}
    path = run_dir / SUMMARY
    if os.path.lexists(path):
        summary = files.read_json(path, caps.EVALUATION_LOG_BYTES_MAX, "evaluation summary", ExportError)
        if not isinstance(summary, dict):
            raise ExportError(f"{path} is not an evaluation summary (a JSON object)")
        found["summary"] = {k: v for k, v in summary.items() if k != "per_target"}
        if not all(_figure(v, depth=1) for v in found["summary"].values()):
            raise ExportError(f"{path} is not an evaluation summary: its entries must be numbers, strings, "
                              "or tables of them")
    return found or None


def _figure(value: Any, depth: int) -> bool:
    """Whether ``value`` is a JSON scalar, or (``depth`` more levels allowed) a table of such."""
    if value is None or isinstance(value, bool | int | float | str):
        return True
    return depth > 0 and isinstance(value, dict) and all(_figure(v, depth - 1) for v in value.values())


def _number(text: str) -> float | str | None:
    try:
        value = float(text)
    except ValueError:
        return text or None
    return value if math.isfinite(value) else None


def _note(record: dict[str, Any]) -> str:
    contract, trained = record["contract"], record["trained"]
    evaluation = (record["evaluation"] or {}).get("latest_periodic") or {}
    success = evaluation.get("success_rate")
    lines = [
        "# Exported pivotctl policy",
        "",
        f"Exported from `{record['source']['file']}` (sha256 {record['source']['sha256'][:12]}...), trained by "
        f"`{' '.join(trained['command'] or ['?'])}` for {trained['steps']} env steps.",
        "",
        f"- `{EXPORTED_MODEL}`: observation [N, {contract['observation_size']}] float32 -> action [N, 2] in [-1, 1], "
        f"the deterministic action; {record['check']['observations']:,} observations checked against "
        f"stable-baselines3, largest difference {record['check']['max_abs_difference']:.2g}.",
        f"- `{EXPORTED_CONTRACT}`: the contract (observation `{contract['observation']}`, actuator "
        f"`{contract['actuator']}`, control step {contract['control_dt']} s, physics step {contract['physics_dt']} s, "
        f"smoothing {'ruckig' if record['smoothing'] else 'none'}), the observation's scales, the env it was "
        "trained in, versions and digests.",
        f"- Trained on part {trained['part']}{' in randomized cells' if trained['randomized_cells'] else ''} "
        f"({', '.join(trained['backends'])}), evaluated on parts {', '.join(trained['evaluated_parts'])}"
        + (f"; latest periodic evaluation: {success:.0%} success" if isinstance(success, float) else "") + ".",
        "",
        "Run it (onnxruntime; neither torch nor stable-baselines3 is loaded):",
        "",
        "    pivotctl eval THIS_FOLDER",
        "    pivotctl rollout THIS_FOLDER --controller policy --target 20",
        "    pivotctl deploy THIS_FOLDER --driver mock --target 20",
        "",
    ]
    return "\n".join(lines)
