"""A training run's directory: what it holds, and the run file that rebuilds its env.

    run/
      run.json           everything needed to rebuild the env, and the policy's contract
      policy.zip         the latest policy (stable-baselines3 PPO)
      best.zip           the policy with the best periodic evaluation so far
      vecnormalize.pkl   reward-normalization statistics, if the preset normalizes rewards
      checkpoints/       pivot_<steps>_steps.zip (+ pivot_vecnormalize_<steps>_steps.pkl)
      episodes.csv       one row per training episode: step, return, length, success, final error, target
      evaluations.csv    one row per periodic evaluation
      reward_curve.png   mean episode return against env steps (the paper's Fig. 2)
      recordings/        eval_<steps>.rrd: the first run of each target of every periodic evaluation (Rerun)
      tb/                TensorBoard logs
"""

from __future__ import annotations

import csv
import dataclasses
import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import pivotctl
from pivotctl import rules
from pivotctl.env import PivotEnv
from pivotctl.presets import TrainConfig
from pivotctl.scene import SceneError, scene_from_dict
from robots.limits import LimitsError, cell_limits

RUN_FILE = "run.json"
POLICY = "policy.zip"
BEST = "best.zip"
VECNORMALIZE = "vecnormalize.pkl"
CHECKPOINTS = "checkpoints"
EPISODES = "episodes.csv"
EVALUATIONS = "evaluations.csv"
REWARD_CURVE = "reward_curve.png"
TENSORBOARD = "tb"
RECORDINGS = "recordings"
CHECKPOINT_PREFIX = "pivot"
FORMAT = "pivotctl-run/1"
_VERSIONED = ("mujoco", "gymnasium", "stable-baselines3", "torch", "numpy")


class RunError(ValueError):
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

    def make(self, randomize: bool = False) -> PivotEnv:
        """A fresh env as trained on: the nominal cell, or with ``randomize`` as drawn for training."""
        scene = scene_from_dict(self.scene)
        smoothing = None if self.smoothing is None else cell_limits(scene, self.smoothing)
        kwargs = dataclasses.asdict(self) | {"scene": scene, "target_range": tuple(self.target_range), "smoothing": smoothing}
        return PivotEnv(**kwargs, randomize=randomize)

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
    """Call ``write`` on a temporary path beside ``path``, then move the result into place."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    tmp.replace(path)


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
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunError(f"{path} is not a readable run file: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise RunError(f"{path} is not a pivotctl run file (format {FORMAT!r} expected)")
    return data


def env_spec(run: dict[str, Any]) -> EnvSpec:
    """The env spec recorded in a run file."""
    try:
        spec = EnvSpec(**run["env"])
        scene = scene_from_dict(spec.scene)
        if spec.smoothing is not None:
            cell_limits(scene, spec.smoothing)
    except (KeyError, TypeError, SceneError, LimitsError) as exc:
        raise RunError(f"the run file's env is not valid: {exc}") from None
    return spec


def latest_checkpoint(run_dir: Path) -> tuple[int, Path] | None:
    """The step count and path of the newest checkpoint in ``run_dir``, if any."""
    found = []
    for path in (Path(run_dir) / CHECKPOINTS).glob(f"{CHECKPOINT_PREFIX}_*_steps.zip"):
        match = re.fullmatch(rf"{CHECKPOINT_PREFIX}_(\d+)_steps\.zip", path.name)
        if match:
            found.append((int(match.group(1)), path))
    return max(found) if found else None


def checkpoint_vecnormalize(run_dir: Path, steps: int) -> Path:
    """Where the normalization statistics of the checkpoint at ``steps`` lie (SB3's naming)."""
    return Path(run_dir) / CHECKPOINTS / f"{CHECKPOINT_PREFIX}_vecnormalize_{steps}_steps.pkl"
