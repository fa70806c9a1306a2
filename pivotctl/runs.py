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
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pivotctl
from pivotctl import caps, files, interface, specs
from pivotctl.errors import InputError
from pivotctl.folders import atomic_write, with_temporaries
from pivotctl.presets import TrainConfig
from pivotctl.robots.limits import cell_limits
from pivotctl.scene import Scene, scene_from_dict

if TYPE_CHECKING:
    from pivotctl.env import PivotEnv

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
LOCK_TRIES = 10
"""Times a lock is taken again when the lock file is replaced meanwhile (each by a holder that removed it)."""
FORMAT = "pivotctl-run/1"
NORMALIZATION_FORMAT = "pivotctl-vecnormalize/1"
NORMALIZATION_FIELDS = ("gamma", "epsilon", "clip_reward", "ret_mean", "ret_var", "ret_count")
"""What reward normalization (VecNormalize) needs to continue: its discount, epsilon and clip, and the
running mean, variance and count of the discounted return."""
ARTIFACTS = (RUN_FILE, POLICY, BEST, VECNORMALIZE, CHECKPOINTS, EPISODES, EVALUATIONS, REWARD_CURVE, TENSORBOARD,
             RECORDINGS)
"""What training writes to a run folder (besides the lock)."""
LOGS = {EPISODES: caps.EPISODE_LOG_BYTES_MAX, EVALUATIONS: caps.EVALUATION_LOG_BYTES_MAX}
"""The run's CSV logs, each with the most bytes read of it."""
SCORE_COLUMNS = ("success_rate", "mean_abs_error")
"""The columns of the evaluation log that rank a run's evaluations (:func:`best_score`)."""
STEP_DIGITS_MAX = 18
"""Digits of a step count in a log (the step cap has 9; 18 still fit a 64-bit integer)."""
_VERSIONED = ("mujoco", "gymnasium", "stable-baselines3", "torch", "numpy")


class RunError(InputError):
    """A folder or file that is not a usable pivotctl run."""


class LockBusy(RunError):
    """Another process holds the folder's lock (:class:`RunLock`): ``holder`` is its PID, where the lock says it."""

    def __init__(self, message: str, holder: int | None) -> None:
        super().__init__(message)
        self.holder = holder


@dataclass(frozen=True)
class EnvSpec:
    """The keyword arguments of :class:`PivotEnv` that a run was trained with.

    Commands get one from :func:`pivotctl.specs.resolve_spec`, run files from :func:`env_spec`; the run
    file holds it as plain tables (:func:`dataclasses.asdict`).
    """

    scene: Scene
    part: str = "1"
    backend: str = "mujoco"
    actuator: str = "position"
    observation: str = "full"
    target_range: tuple[float, float] = (-40.0, 40.0)
    init_noise: float = 0.5
    smoothing: dict[str, Any] | None = None
    """The robot limits of the ruckig setpoint smoothing (a limits file's tables), or None for none."""

    def make(self, randomize: bool = False, believed: Scene | None = None) -> PivotEnv:
        """A fresh env as trained on: the nominal cell, or with ``randomize`` as drawn for training (the
        simulation-only effects of :class:`pivotctl.wrappers.SimEffects`).

        ``believed`` is the scene the policy is told it acts in: its part of this name is the one the
        ``part`` observation describes (None: the part held).
        """
        from pivotctl.env import PivotEnv  # gymnasium and the simulators: only where an env is made, not to read a run

        scene = self.scene
        smoothing = None if self.smoothing is None else cell_limits(scene, self.smoothing)
        kwargs = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        kwargs |= {"scene": scene, "target_range": tuple(self.target_range), "smoothing": smoothing}
        declared = None if believed is None else believed.part(self.part)
        return PivotEnv(**kwargs, randomize=randomize, declared_part=declared)

    def contract(self) -> dict[str, Any]:
        """What a policy trained on this env expects to see and is expected to do (:func:`pivotctl.interface.contract`)."""
        return interface.contract(self.observation, self.actuator, self.scene)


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


def log_rows(path: Path) -> Iterator[list[str]]:
    """The header of a run's CSV log (:data:`LOGS`), then its rows; :class:`RunError` on a row that is
    not a whole step count followed by numbers (or empty fields, where a value is undefined)."""
    rows = files.csv_rows(path, LOGS[path.name], "run log", RunError)
    header = next(rows)
    if header[0] != "step":
        raise RunError(f"{path} is not a run's log: its first column is {header[0][:40]!r}, not 'step'")
    yield header
    for number, row in enumerate(rows, start=1):
        if not (row[0].isascii() and row[0].isdigit() and len(row[0]) <= STEP_DIGITS_MAX):
            raise RunError(f"{path}: row {number} has step {row[0][:40]!r}, not a whole number of steps")
        for name, value in zip(header[1:], row[1:], strict=True):
            if value and not _number_text(value):
                raise RunError(f"{path}: row {number} has {name} {value[:40]!r}, not a number")
        yield row


def _number_text(text: str) -> bool:
    """Whether ``text`` is a number as Python's ``float`` reads it (nan and inf included, as the logs write them)."""
    try:
        float(text)
    except ValueError:
        return False
    return True


def check_logs(run_dir: Path) -> None:
    """:class:`RunError` unless each of the run's logs that is there reads as :func:`log_rows` reads it,
    and its evaluations rank (:func:`best_score`): what resuming the run reads of them."""
    for name in LOGS:
        path = Path(run_dir) / name
        if os.path.lexists(path):
            for _ in log_rows(path):
                pass
    best_score(run_dir)


def evaluation_scores(run_dir: Path) -> list[tuple[int, float, float]]:
    """(step, success rate, mean |error|) of each of the run's logged evaluations, in order (none without a
    log); :class:`RunError` on a log without those columns or an evaluation without a value in them."""
    path = Path(run_dir) / EVALUATIONS
    if not os.path.lexists(path):
        return []
    header, *rows = log_rows(path)
    if not set(SCORE_COLUMNS) <= set(header):
        raise RunError(f"{path} is not a run's evaluation log: it has no {' or '.join(SCORE_COLUMNS)} column")
    success, error = (header.index(name) for name in SCORE_COLUMNS)
    try:
        return [(int(row[0]), float(row[success]), float(row[error])) for row in rows]
    except ValueError:
        raise RunError(f"{path}: an evaluation has no {' or '.join(SCORE_COLUMNS)}") from None


def score(evaluation: tuple[int, float, float]) -> tuple[float, float]:
    """How training ranks an evaluation of :func:`evaluation_scores` to keep ``best.zip``: by success rate,
    then by the smaller mean |error|."""
    return evaluation[1], -evaluation[2]


def best_score(run_dir: Path) -> tuple[float, float] | None:
    """The best :func:`score` of the run's logged evaluations, None if none is logged (a resumed run keeps its
    ``best.zip`` unless an evaluation beats this)."""
    return max(map(score, evaluation_scores(run_dir)), default=None)


def truncate_log(path: Path, max_step: int) -> None:
    """Drop the rows of the CSV log at ``path`` whose step is past ``max_step``."""
    if not os.path.lexists(path):
        return
    rows = log_rows(path)
    kept, dropped = [next(rows)], 0
    for row in rows:
        if int(row[0]) <= max_step:
            kept.append(row)
        else:
            dropped += 1
    if dropped:
        def write(tmp: Path) -> None:
            with tmp.open("w", newline="") as f:
                csv.writer(f).writerows(kept)
        atomic_write(path, write)


def read_run_file(run_dir: Path) -> dict[str, Any]:
    """The run file of ``run_dir``; :class:`RunError` if the folder is not a run."""
    path = Path(run_dir) / RUN_FILE
    if not os.path.lexists(path):
        if not os.path.lexists(run_dir):
            raise RunError(f"{run_dir} does not exist")
        raise RunError(f"{run_dir} is not a pivotctl run (no {RUN_FILE})")
    data = files.read_json(path, caps.RUN_FILE_BYTES_MAX, "run file", RunError)
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise RunError(f"{path} is not a pivotctl run file (format {FORMAT!r} expected)")
    return data


def env_spec(run: dict[str, Any]) -> EnvSpec:
    """The env spec recorded in a run file (its scene's tables read into a :class:`Scene`), checked by
    :func:`pivotctl.specs.check_spec` as every command's env is (a run file is data from anyone)."""
    try:
        if "env" not in run:
            raise KeyError("it has no env")
        env = run["env"]
        if not isinstance(env, dict):
            raise TypeError(f"env must be a table, got {type(env).__name__}")
        known = {f.name for f in dataclasses.fields(EnvSpec)}
        if unknown := sorted(set(env) - known):
            raise KeyError(f"unknown key {unknown[0]!r} in env (known: {', '.join(sorted(known))})")
        if "scene" not in env:
            raise KeyError("env has no scene")
        spec = EnvSpec(**env | {"scene": scene_from_dict(env["scene"])})
        specs.check_spec(spec)
    except (KeyError, TypeError, ValueError) as exc:  # SceneError, LimitsError and SpecError among them
        why = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc  # a KeyError's str() is its repr
        raise RunError(f"the run file's env is not valid: {' '.join(str(why).split())}") from None
    return spec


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
    data = files.read_json(Path(path), caps.NORMALIZATION_BYTES_MAX, "statistics file", RunError)
    if not isinstance(data, dict) or data.get("format") != NORMALIZATION_FORMAT:
        raise RunError(f"{path} is not a normalization statistics file (format {NORMALIZATION_FORMAT!r} expected)")
    stats = {}
    for key in NORMALIZATION_FIELDS:
        value = data.get(key)
        if not specs.finite_number(value):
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


def lock_named(run_dir: Path) -> bool:
    """Whether ``run_dir``'s lock file names a process: one writing there now, or one killed while it did. Only
    the writer that then takes the lock can tell the folder's state (:class:`RunLock`); an empty lock file was
    released in order."""
    lock = Path(run_dir) / LOCK
    return lock.is_file() and lock.stat().st_size > 0


def check_claimable(run_dir: Path) -> bool:
    """Check that a new run may be made in ``run_dir``, and say whether what is there must be cleared first: False
    for a folder with no run (free, or holding only files of other names), True for a run killed before its first
    checkpoint (still ``running``, nothing to resume: it starts over). :class:`RunError` where it holds a run, or
    no run but a file of a name training writes (someone else's). Training checks again under the run's lock;
    the command line checks first, so that a refusal comes before the training modules load."""
    run_dir = Path(run_dir)
    if not (run_dir / RUN_FILE).exists():
        taken = [name for name in written_names() if os.path.lexists(run_dir / name)]
        if taken:
            raise RunError(f"{run_dir} holds {', '.join(taken[:4])}, which training writes, but no run; nothing "
                           "there is written over: choose another --out")
        return False
    if read_run_file(run_dir).get("status") != "running" or latest_checkpoint(run_dir) is not None:
        raise RunError(f"{run_dir} already holds a run; continue it with --resume {run_dir} or choose another --out")
    return True


def written_names() -> tuple[str, ...]:
    """Every name training writes in a run folder: :data:`ARTIFACTS` and their temporary names (not the lock)."""
    return with_temporaries(ARTIFACTS)


def clear(run_dir: Path) -> None:
    """Remove what training wrote to ``run_dir`` (:func:`written_names`), but not the lock nor anything else."""
    for name in written_names():
        path = Path(run_dir) / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)


class RunLock:
    """The one writer of a run folder: an exclusive ``fcntl.flock`` on ``run_dir/.lock``, which holds the PID.

    The kernel releases the lock when its process ends, however it ends; a lock file that still names
    a process (one killed before it could clear it) is then taken over, and :attr:`took_over` says from
    whom. A ``.lock`` that holds anything but a PID is not pivotctl's and is refused, never written
    over. The file may be removed once released (by a command removing the folder it made): a lock
    taken on a file that is no longer at its path is dropped and taken again on the new one. Any
    folder a command writes as one writer uses it (a run folder, ``eval --out``). Use as a context
    manager; the folder must exist.
    """

    def __init__(self, run_dir: Path, name: str = LOCK) -> None:
        self.path = Path(run_dir) / name
        self.took_over: int | None = None
        """The PID in a lock file whose process ended without releasing it, if any."""
        self._fd: int | None = None

    def __enter__(self) -> RunLock:
        for _ in range(LOCK_TRIES):
            fd = self._open()
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = self._pid(fd)
                os.close(fd)
                who = f"process {holder}" if holder is not None else "another process"
                raise LockBusy(f"{self.path.parent} is in use: {who} is writing to it (holding {self.path})",
                               holder) from None
            if self._current(fd):
                break
            os.close(fd)  # its holder removed it after we opened it: lock the file now at the path
        else:
            raise RunError(f"cannot lock {self.path}: it was replaced {LOCK_TRIES} times while being locked")
        try:
            text = os.pread(fd, 32, 0).decode(errors="replace").strip()
            if text and not text.isdigit():
                raise RunError(f"{self.path} is not a pivotctl lock (it holds {text[:20]!r}); it is not written "
                               "over: remove it or choose another folder")
            self.took_over = int(text) if text else None
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError as exc:  # a full disk: the lock cannot name its holder
            os.close(fd)
            raise RunError(f"cannot write to {self.path.parent}: {exc.strerror or exc}") from None
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        return self

    def _open(self) -> int:
        try:
            return os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as exc:
            raise RunError(f"cannot write to {self.path.parent}: {exc.strerror or exc}") from None

    def _current(self, fd: int) -> bool:
        """Whether the locked ``fd`` is still the file at :attr:`path` (not one removed since it was opened)."""
        try:
            return os.path.samestat(os.fstat(fd), os.stat(self.path, follow_symlinks=False))
        except FileNotFoundError:
            return False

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
