"""stable-baselines3 callbacks for a training run: episode log, periodic evaluation, checkpoints, progress, stop."""

from __future__ import annotations

import csv
import dataclasses
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from datetime import timedelta
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecNormalize

from pivotctl import runs
from pivotctl.demos import Imitation
from pivotctl.evaluation import Summary, evaluate
from pivotctl.recording import Recording, RolloutTrace
from pivotctl.runs import EnvSpec


class _CsvLog:
    """Append rows to a CSV file, writing the header only when the file is new."""

    def __init__(self, path: Path, fields: Sequence[str]) -> None:
        new = not path.exists()
        self._file = path.open("a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=list(fields))
        if new:
            self._writer.writeheader()

    def write(self, row: dict) -> None:
        self._writer.writerow(row)
        self._file.flush()

    def close(self) -> None:
        self._file.close()


class EpisodeLog(BaseCallback):
    """One row per finished training episode in ``episodes.csv`` (appended to on resume)."""

    FIELDS = ("step", "return", "length", "success", "final_error", "target")

    def __init__(self, run_dir: Path) -> None:
        super().__init__()
        self.path = run_dir / runs.EPISODES

    def _on_training_start(self) -> None:
        self._log = _CsvLog(self.path, self.FIELDS)

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            if "episode" in info:
                self._log.write({"step": self.num_timesteps, "return": info["episode"]["r"],
                                 "length": info["episode"]["l"], "success": int(info["success"]),
                                 "final_error": info["error"], "target": info["target"]})
        return True

    def _on_training_end(self) -> None:
        self._log.close()


class PeriodicEval(BaseCallback):
    """Every ``every`` env steps, evaluate the deterministic policy on fixed targets.

    Logs success rate and mean error (TensorBoard and ``evaluations.csv``), records the first run of
    each target to ``recordings/eval_<step>.rrd``, and keeps the best policy
    so far (highest success, then lowest error) as ``best.zip`` beside the latest. With
    ``stop_at``, learning ends once an evaluation reaches that success rate. With ``at_start``, a
    fresh run is also evaluated before its first step (a policy pretrained on demonstrations).
    ``parts`` evaluates on each of these catalog parts (by default the run's own), and ``backends`` on
    each of these simulators (by default the run's own): a policy trained on both is judged on both.
    ``on_evaluation(step, summary)`` is called after each evaluation, once it is logged.
    """

    FIELDS = ("step", "wall_time", "episodes", "success_rate", "drop_rate", "mean_abs_error", "mean_steps_to_success")

    def __init__(self, spec: EnvSpec, run_dir: Path, targets: Sequence[float], runs_per_target: int, every: int,
                 seed: int = 0, stop_at: float | None = None, at_start: bool = False,
                 parts: Sequence[str] | None = None, backends: Sequence[str] | None = None,
                 on_evaluation: Callable[[int, Summary], None] | None = None) -> None:
        super().__init__()
        self.at_start = at_start
        self.on_evaluation = on_evaluation
        """Called with (step, summary) after each evaluation is logged (a tuner's report)."""
        self.parts = tuple(parts or (spec.part,))
        self.backends = tuple(backends or (spec.backend,))
        self.spec, self.run_dir, self.targets = spec, run_dir, tuple(targets)
        self.runs_per_target, self.every, self.seed, self.stop_at = runs_per_target, every, seed, stop_at
        self.latest: Summary | None = None
        self.on_cell: Callable[[int, int], None] | None = None
        """Called with (cells done, cells) as an evaluation goes, from none done to all (a progress display)."""
        self.best = runs.best_score(run_dir)
        """The best (success rate, minus mean absolute error) so far: a resumed run's best.zip is kept unless beaten."""
        self.last_step: int | None = None
        self._start = time.perf_counter()

    def _on_training_start(self) -> None:
        self._next = (self.num_timesteps // self.every + 1) * self.every
        if self.at_start and self.num_timesteps == 0:
            self.run()

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._next += self.every
            self.run()
        return not self.reached_goal

    @property
    def reached_goal(self) -> bool:
        """Whether the latest evaluation reached ``stop_at``."""
        return self.stop_at is not None and self.latest is not None and self.latest.success_rate >= self.stop_at

    def run(self) -> Summary:
        """Evaluate now; log, and save ``best.zip`` if this is the best so far."""
        def act(obs: np.ndarray) -> np.ndarray:
            return self.model.predict(obs, deterministic=True)[0]

        step, per_target = self.num_timesteps, self.runs_per_target
        scene = self.spec.scene
        cells = [(backend, part) for backend in self.backends for part in self.parts]

        def entity(backend: str, part: str, target: float) -> str:
            simulator = f"/{backend}" if len(self.backends) > 1 else ""
            return f"train/step{step}{simulator}/part{part}/target{target:g}"

        recording = Recording(self.run_dir / runs.RECORDINGS / f"eval_{step}.rrd", entity(*cells[0], self.targets[0]))
        results = []
        try:
            for done, (backend, part) in enumerate(cells):
                if self.on_cell is not None:
                    self.on_cell(done, len(cells))
                def trace(i: int, backend: str = backend, part: str = part) -> RolloutTrace | None:
                    if i % per_target:  # the first run of each target
                        return None
                    return recording.trace(entity(backend, part, self.targets[i // per_target]), scene, part)

                spec = dataclasses.replace(self.spec, part=part, backend=backend)
                results += evaluate(spec.make, act, self.targets, per_target, self.seed, trace=trace)
        finally:
            recording.close()
        summary = Summary.of(results)
        self.latest, self.last_step = summary, self.num_timesteps
        if self.on_cell is not None:
            self.on_cell(len(cells), len(cells))
        self.logger.record("eval/success_rate", summary.success_rate)
        self.logger.record("eval/mean_abs_error", summary.mean_abs_error)
        self.logger.record("eval/drop_rate", summary.drop_rate)
        log = _CsvLog(self.run_dir / runs.EVALUATIONS, self.FIELDS)
        wall_time = round(time.perf_counter() - self._start, 2)
        log.write({"step": self.num_timesteps, "wall_time": wall_time} | dataclasses.asdict(summary))
        log.close()
        score = runs.score((self.num_timesteps, summary.success_rate, summary.mean_abs_error))
        if self.best is None or score > self.best:
            self.best = score
            runs.atomic_write(self.run_dir / runs.BEST, self.model.save)
        if self.on_evaluation is not None:
            self.on_evaluation(step, summary)
        return summary


def normalization_stats(venv: VecNormalize) -> dict[str, float]:
    """What reward normalization needs to continue, as plain numbers (see :func:`runs.write_normalization`)."""
    return {"gamma": venv.gamma, "epsilon": venv.epsilon, "clip_reward": venv.clip_reward,
            "ret_mean": float(venv.ret_rms.mean), "ret_var": float(venv.ret_rms.var),
            "ret_count": float(venv.ret_rms.count)}


def save_checkpoint(model: BaseAlgorithm, run_dir: Path) -> Path:
    """Checkpoint ``model`` at its step count in ``run_dir/checkpoints``; the path of its zip.

    Each file is written beside its place and renamed into it; the normalization statistics (JSON,
    never a pickle) go first, so that a checkpoint zip is only ever seen with its statistics beside it.
    """
    steps = model.num_timesteps
    path = runs.checkpoint_path(run_dir, steps)
    path.parent.mkdir(exist_ok=True)
    venv = model.get_vec_normalize_env()
    if venv is not None:
        runs.write_normalization(runs.checkpoint_vecnormalize(run_dir, steps), normalization_stats(venv))
    runs.atomic_write(path, model.save)
    return path


class Checkpoint(BaseCallback):
    """A checkpoint (:func:`save_checkpoint`) whenever the step count passes a multiple of ``every``.

    Replaces SB3's ``CheckpointCallback``, which writes in place and pickles the normalization.
    """

    def __init__(self, run_dir: Path, every: int) -> None:
        super().__init__()
        self.run_dir, self.every = run_dir, every

    def _on_training_start(self) -> None:
        self._next = (self.num_timesteps // self.every + 1) * self.every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._next = (self.num_timesteps // self.every + 1) * self.every
            save_checkpoint(self.model, self.run_dir)
        return True


class DemoAnchor(BaseCallback):
    """A few imitation steps on the demonstrations after every PPO update (before each rollout but the first)."""

    def __init__(self, imitation: Imitation, steps: int) -> None:
        super().__init__()
        self.imitation, self.steps = imitation, steps
        self._first = True

    def _on_rollout_start(self) -> None:
        if not self._first:
            self.imitation.steps(self.steps)
        self._first = False

    def _on_step(self) -> bool:
        return True


class ProgressLines:
    """Progress as plain lines, for a console that is no terminal (a log file, a pipe), where rich would
    print its bar once, at the end: a line (``what``, done of ``total`` ``unit``, the rate, the time left,
    then ``details``) whenever a tenth of the work or a minute has gone by since the last, each flushed as
    it is written, so that a log fills while the work runs."""

    SHARE = 0.1
    """The share of ``total`` after which a line is due."""
    SECONDS = 60.0
    """The time after which a line is due, s."""

    def __init__(self, console: Console, what: str, total: int, completed: int = 0, unit: str = "") -> None:
        self.console, self.what, self.total, self.completed = console, what, total, completed
        self.unit = f" {unit}" if unit else ""
        self._start = self._shown_at = time.perf_counter()
        self._first = self._shown = completed

    def advance(self) -> None:
        """One more done."""
        self.update(self.completed + 1)

    def update(self, completed: int, details: str = "") -> None:
        """``completed`` done so far: a line if one is due."""
        self.completed, now = completed, time.perf_counter()
        if completed == self._shown or (completed - self._shown < self.SHARE * self.total
                                        and now - self._shown_at < self.SECONDS):
            return
        self._shown, self._shown_at = completed, now
        rate = (completed - self._first) / max(now - self._start, 1e-9)
        left = timedelta(seconds=round(max(self.total - completed, 0) / rate))
        self.console.print(f"{self.what}: {completed:,}/{self.total:,}{self.unit} ({completed / self.total:.0%}), "
                           f"{rate:,.{0 if rate >= 10 else 1}f}{self.unit}/s, ETA {left}{details}",
                           soft_wrap=True, markup=False, highlight=False)
        self.console.file.flush()


class ProgressBar(BaseCallback):
    """Training's progress: steps, steps per second, the time left, mean episode return (last 100) and
    the latest evaluation's success, or how far a running evaluation has got (cells of backends x parts).
    On a terminal a rich bar; on a log or a pipe :class:`ProgressLines`."""

    def __init__(self, total: int, console: Console, evaluation: PeriodicEval) -> None:
        super().__init__()
        self.total, self.console, self.evaluation = total, console, evaluation

    def _on_training_start(self) -> None:
        self._lines = None if self.console.is_terminal else ProgressLines(self.console, "train", self.total,
                                                                          self.num_timesteps, unit="steps")
        self._progress = Progress(
            TextColumn("[bold]train"), BarColumn(bar_width=8), MofNCompleteColumn(), TextColumn("{task.fields[fps]}/s"),
            TextColumn("return {task.fields[reward]}"), TextColumn("eval {task.fields[success]}"), TextColumn("ETA"),
            TimeRemainingColumn(compact=True), console=self.console, transient=False,  # within 80 columns
            disable=self._lines is not None,  # on a log rich prints the bar once, at its end: the lines instead
        )
        self._progress.start()
        self._task = self._progress.add_task("train", total=self.total, completed=self.num_timesteps,
                                             fps="-", reward="-", success="-")
        self._t0, self._n0 = time.perf_counter(), self.num_timesteps
        self.evaluation.on_cell = self._evaluating

    def _evaluating(self, done: int, cells: int) -> None:
        """Show an evaluation under way in the success column, and its result once done."""
        latest = self.evaluation.latest
        text = f"running {done}/{cells}" if done < cells else (f"{latest.success_rate:.0%}" if latest else "-")
        self._progress.update(self._task, success=text)
        self._progress.refresh()

    def _on_step(self) -> bool:
        if self.n_calls % 50 == 0:
            buffer = self.model.ep_info_buffer
            latest = self.evaluation.latest
            elapsed = max(time.perf_counter() - self._t0, 1e-9)
            reward = f"{np.mean([e['r'] for e in buffer]):.1f}" if buffer else "-"
            success = f"{latest.success_rate:.0%}" if latest else "-"
            self._progress.update(self._task, completed=self.num_timesteps,
                                  fps=f"{(self.num_timesteps - self._n0) / elapsed:,.0f}", reward=reward, success=success)
            if self._lines is not None:
                self._lines.update(self.num_timesteps, f", return {reward}, eval {success}")
        return True

    def _on_training_end(self) -> None:
        self._progress.update(self._task, completed=self.num_timesteps)
        self._progress.stop()


class StopOnSignal(BaseCallback):
    """Ends learning at the next step once SIGINT or SIGTERM has arrived (see :func:`catch_signals`)."""

    def __init__(self) -> None:
        super().__init__()
        self.signal: int | None = None

    def _on_step(self) -> bool:
        return self.signal is None


@contextmanager
def catch_signals(stop: StopOnSignal) -> Iterator[None]:
    """Route SIGINT and SIGTERM to ``stop`` instead of killing the process, for the duration.

    Only the main thread can take signals; elsewhere (a Ray Tune trial's thread) this does nothing,
    and whoever runs that thread stops it.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        stop.signal = signum

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
