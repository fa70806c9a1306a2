"""A training run's directory: what it holds, and the run file that rebuilds its env.

    run/
      .lock              the PID of the one process writing to the run, locked by it (fcntl.flock)
      run.json           everything needed to rebuild the env, and the policy's contract
      policy.zip         the latest policy (stable-baselines3 PPO)
      best.zip           the policy with the best periodic evaluation so far
      vecnormalize.json  reward-normalization statistics, if the preset normalizes rewards
      checkpoints/       pivot_<steps>_steps.zip (+ pivot_vecnormalize_<steps>_steps.json)
      episodes.csv       one row per training episode: step, return, length, success, final error, target
      evaluations.csv    one row per periodic evaluation
      reward_curve.png   mean episode return against env steps (the paper's Fig. 2)
      recordings/        eval_<steps>.rrd: the first run of each target of every periodic evaluation (Rerun)
      tb/                TensorBoard logs

Every file is written beside its place and then renamed into it, so none is ever seen half written.
Resuming reads the checkpoints as data (JSON and tensors), never as pickles: a run folder from
elsewhere cannot run code.
"""

from __future__ import annotations

import csv
import dataclasses
import fcntl
import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import pivotctl
from pivotctl import backends, caps, rules
from pivotctl.backends import ACTUATORS
from pivotctl.env import PivotEnv
from pivotctl.errors import InputError
from pivotctl.presets import TrainConfig
from pivotctl.robots.limits import LimitsError, cell_limits
from pivotctl.scene import Scene, SceneError, scene_from_dict

RUN_FILE = "run.json"
POLICY = "policy.zip"
BEST = "best.zip"
VECNORMALIZE = "vecnormalize.json"
CHECKPOINTS = "checkpoints"
EPISODES = "episodes.csv"
EVALUATIONS = "evaluations.csv"
REWARD_CURVE = "reward_curve.png"
TENSORBOARD = "tb"
RECORDINGS = "recordings"
CHECKPOINT_PREFIX = "pivot"
LOCK = ".lock"
FORMAT = "pivotctl-run/1"
NORMALIZATION_FORMAT = "pivotctl-vecnormalize/1"
NORMALIZATION_FIELDS = ("gamma", "epsilon", "clip_reward", "ret_mean", "ret_var", "ret_count")
"""What reward normalization (VecNormalize) needs to continue: its discount, epsilon and clip, and the
running mean, variance and count of the discounted return."""
ARTIFACTS = (RUN_FILE, POLICY, BEST, VECNORMALIZE, CHECKPOINTS, EPISODES, EVALUATIONS, REWARD_CURVE, TENSORBOARD,
             RECORDINGS)
"""What training writes to a run folder (besides the lock)."""
_VERSIONED = ("mujoco", "gymnasium", "stable-baselines3", "torch", "numpy")


class RunError(InputError):
    """A folder or file that is not a usable pivotctl run."""


@dataclass(frozen=True)
class EnvSpec:
    """The keyword arguments of :class:`PivotEnv` that a run was trained with."""

    scene: dict[str, Any]
    part: str = "1"
    backend: str = "mujoco"
    actuator: str = "position"
    observation: str = "full"
    target_range: tuple[float, float] = (-40.0, 40.0)
    init_noise: float = 0.5
    smoothing: dict[str, Any] | None = None
    """The robot limits of the ruckig setpoint smoothing (a limits file's tables), or None for none."""

    def make(self, randomize: bool = False, believed: dict[str, Any] | None = None) -> PivotEnv:
        """A fresh env as trained on: the nominal cell, or with ``randomize`` as drawn for training.

        ``believed`` is the scene the policy is told it acts in: its part of this name is the one the
        ``part`` observation describes (None: the part held).
        """
        scene = scene_from_dict(self.scene)
        smoothing = None if self.smoothing is None else cell_limits(scene, self.smoothing)
        kwargs = dataclasses.asdict(self) | {"scene": scene, "target_range": tuple(self.target_range), "smoothing": smoothing}
        declared = None if believed is None else scene_from_dict(believed).part(self.part)
        return PivotEnv(**kwargs, randomize=randomize, declared_part=declared)

    def contract(self) -> dict[str, Any]:
        """What a policy trained on this env expects to see and is expected to do."""
        scene = scene_from_dict(self.scene)
        return {
            "observation": self.observation,
            "observation_size": rules.observation_size(self.observation),  # type: ignore[arg-type]
            "action": ["arm setpoint / joint limit" if self.actuator == "position" else "arm motor command",
                       "finger closure (-1 open, +1 closed)"],
            "actuator": self.actuator,
            "control_dt": scene.sim.control_dt,
            "physics_dt": scene.sim.physics_dt,
            "observation_normalization": "none (fixed scales in pivotctl.rules)",
        }


def versions() -> dict[str, str]:
    """Versions of pivotctl and of the packages that shape a trained policy."""
    return {"pivotctl": pivotctl.__version__} | {name: metadata.version(name) for name in _VERSIONED}


def write_run_file(run_dir: Path, spec: EnvSpec, preset: str, config: TrainConfig, seed: int,
                   steps_done: int, status: str, command: list[str], resumes: list[list[str]]) -> None:
    """Write ``run.json`` (atomically: a reader never sees half a file).

    ``command`` made the run; ``resumes`` are the command lines that continued it, in order.
    """
    data = {
        "format": FORMAT,
        "env": dataclasses.asdict(spec),
        "contract": spec.contract(),
        "preset": preset,
        "config": dataclasses.asdict(config),
        "seed": seed,
        "steps_done": steps_done,
        "status": status,
        "command": command,
        "resumes": resumes,
        "versions": versions(),
    }
    atomic_write(run_dir / RUN_FILE, lambda tmp: tmp.write_text(json.dumps(data, indent=2)))


def atomic_write(path: Path, write: Callable[[Path], Any]) -> None:
    """Call ``write`` on a temporary path beside ``path``, then move the result into place.

    A reader sees the old file or the new one, never part of one; a failed ``write`` leaves nothing.
    """
    tmp = path.with_name(path.name + ".tmp")
    try:
        write(tmp)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def truncate_log(path: Path, max_step: int) -> None:
    """Drop the rows of the CSV log at ``path`` whose step is past ``max_step``."""
    if not path.is_file():
        return
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    kept = rows[:1] + [row for row in rows[1:] if row and int(row[0]) <= max_step]
    if len(kept) != len(rows):
        def write(tmp: Path) -> None:
            with tmp.open("w", newline="") as f:
                csv.writer(f).writerows(kept)
        atomic_write(path, write)


def read_run_file(run_dir: Path) -> dict[str, Any]:
    """The run file of ``run_dir``; :class:`RunError` if the folder is not a run."""
    path = Path(run_dir) / RUN_FILE
    if not path.is_file():
        raise RunError(f"{run_dir} is not a pivotctl run (no {RUN_FILE})")
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError) as exc:  # ValueError: also not JSON, and ints past Python's digit limit
        raise RunError(f"{path} is not a readable run file: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise RunError(f"{path} is not a pivotctl run file (format {FORMAT!r} expected)")
    return data


def env_spec(run: dict[str, Any]) -> EnvSpec:
    """The env spec recorded in a run file, every field checked (a run file is data from anyone)."""
    try:
        spec = EnvSpec(**run["env"])
        scene = scene_from_dict(spec.scene)
        _check_env_fields(spec, scene)
        if spec.smoothing is not None:
            if not isinstance(spec.smoothing, dict):
                raise TypeError(f"smoothing must be a table of robot limits or null, got {spec.smoothing!r}")
            cell_limits(scene, spec.smoothing)
    except (KeyError, TypeError, ValueError, SceneError, LimitsError) as exc:
        raise RunError(f"the run file's env is not valid: {' '.join(str(exc).split())}") from None
    return spec


def _check_env_fields(spec: EnvSpec, scene: Scene) -> None:
    """The env's choices and numbers beside the scene: known names, finite numbers in range."""
    if not isinstance(spec.part, str) or spec.part not in scene.parts:
        raise ValueError(f"part {spec.part!r} is not in the scene's catalog ({', '.join(sorted(scene.parts))})")
    for name, value, known in (("backend", spec.backend, backends.names()), ("actuator", spec.actuator, ACTUATORS),
                               ("observation", spec.observation, rules.OBSERVATION_MODES)):
        if not isinstance(value, str) or value not in known:
            raise ValueError(f"{name} {value!r} is not one of {', '.join(known)}")
    target_range = spec.target_range
    if (not isinstance(target_range, list | tuple) or len(target_range) != 2
            or not all(_finite_number(v) for v in target_range)):
        raise ValueError(f"target_range must be two finite numbers, got {target_range!r}")
    lo, hi, limit = *target_range, scene.arm.joint_limit_deg
    if not -limit <= lo <= hi <= limit:
        raise ValueError(f"target_range [{lo}, {hi}] must be increasing and within +-{limit} deg")
    if not _finite_number(spec.init_noise) or not 0 <= spec.init_noise <= caps.INIT_NOISE_MAX_DEG:
        raise ValueError(f"init_noise must be a number in [0, {caps.INIT_NOISE_MAX_DEG:g}] deg, got {spec.init_noise!r}")


def _finite_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """The step counts and paths of the checkpoints in ``run_dir``, newest first."""
    found = []
    for path in (Path(run_dir) / CHECKPOINTS).glob(f"{CHECKPOINT_PREFIX}_*_steps.zip"):
        match = re.fullmatch(rf"{CHECKPOINT_PREFIX}_(\d+)_steps\.zip", path.name)
        if match:
            found.append((int(match.group(1)), path))
    return sorted(found, reverse=True)


def latest_checkpoint(run_dir: Path) -> tuple[int, Path] | None:
    """The step count and path of the newest checkpoint in ``run_dir``, if any."""
    found = checkpoints(run_dir)
    return found[0] if found else None


def checkpoint_path(run_dir: Path, steps: int) -> Path:
    """Where the checkpoint at ``steps`` lies."""
    return Path(run_dir) / CHECKPOINTS / f"{CHECKPOINT_PREFIX}_{steps}_steps.zip"


def checkpoint_vecnormalize(run_dir: Path, steps: int) -> Path:
    """Where the normalization statistics of the checkpoint at ``steps`` lie (SB3's naming, as JSON)."""
    return Path(run_dir) / CHECKPOINTS / f"{CHECKPOINT_PREFIX}_vecnormalize_{steps}_steps.json"


def write_normalization(path: Path, stats: dict[str, float]) -> None:
    """Write reward-normalization statistics (:data:`NORMALIZATION_FIELDS`) as JSON, atomically."""
    data = {"format": NORMALIZATION_FORMAT} | {key: float(stats[key]) for key in NORMALIZATION_FIELDS}
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(data, indent=2)))


def read_normalization(path: Path) -> dict[str, float]:
    """The statistics of :func:`write_normalization`, each checked; :class:`RunError` if missing or not valid."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError, RecursionError) as exc:  # ValueError: also not JSON, and ints past Python's digit limit
        raise RunError(f"{path} is not a readable statistics file: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != NORMALIZATION_FORMAT:
        raise RunError(f"{path} is not a normalization statistics file (format {NORMALIZATION_FORMAT!r} expected)")
    stats = {}
    for key in NORMALIZATION_FIELDS:
        value = data.get(key)
        if not _finite_number(value):
            raise RunError(f"{path}: {key} is {value!r}, not a finite number")
        stats[key] = float(value)
    if not (0 < stats["gamma"] <= 1 and stats["epsilon"] > 0 and stats["clip_reward"] > 0
            and stats["ret_var"] >= 0 and stats["ret_count"] > 0):
        raise RunError(f"{path}: statistics out of range (gamma in (0, 1], epsilon, clip_reward and count "
                       f"positive, variance not negative)")
    return stats


def check_writable(run_dir: Path) -> None:
    """:class:`RunError` unless files can be made in ``run_dir`` (or, if it does not exist yet, in the
    folder it would be made in). Nothing is left behind: training makes the run folder itself."""
    run_dir = Path(run_dir)
    folder = next((f for f in (run_dir, *run_dir.parents) if f.exists()), run_dir)
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".pivotctl-write-test-"):
            pass
    except OSError as exc:
        raise RunError(f"cannot write to {run_dir}: {exc.strerror or exc}") from None


def clear(run_dir: Path) -> None:
    """Remove what training wrote to ``run_dir`` (:data:`ARTIFACTS`, and temporary files), but not the lock."""
    for name in ARTIFACTS:
        path = Path(run_dir) / name
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)
    for tmp in Path(run_dir).glob("*.tmp"):
        tmp.unlink()


class RunLock:
    """The one writer of a run folder: an exclusive ``fcntl.flock`` on ``run_dir/.lock``, which holds the PID.

    The kernel releases the lock when its process ends, however it ends; a lock file that still names
    a process (one killed before it could clear it) is then taken over, and :attr:`took_over` says from
    whom. Use as a context manager; the folder must exist.
    """

    def __init__(self, run_dir: Path) -> None:
        self.path = Path(run_dir) / LOCK
        self.took_over: int | None = None
        """The PID in a lock file whose process ended without releasing it, if any."""
        self._fd: int | None = None

    def __enter__(self) -> RunLock:
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise RunError(f"cannot write to {self.path.parent}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = self._pid(fd)
            os.close(fd)
            who = f"process {holder}" if holder is not None else "another process"
            raise RunError(f"{self.path.parent} is in use: {who} is writing to it (holding {self.path})") from None
        self.took_over = self._pid(fd)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def __exit__(self, *exc_info: object) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)  # an empty lock file: released in order, nothing to take over
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    @staticmethod
    def _pid(fd: int) -> int | None:
        """The PID written in the lock file, if it holds one."""
        text = os.pread(fd, 32, 0).decode(errors="replace").strip()
        return int(text) if text.isdigit() else None
