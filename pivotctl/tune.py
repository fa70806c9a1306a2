"""``pivotctl tune``: a grid search over training settings and seeds on Ray Tune, one run folder per trial.

An experiment folder holds::

    DIR/
      experiment.json  the experiment as read from its TOML file; --resume checks the file against it
      trials/NAME/     one training run per trial, as ``pivotctl train`` makes it (eval, train --resume work on it)
      tune/            Ray Tune's working state for the current run of the experiment (never read back)
      summary.json     per trial, per configuration (trials grouped by all but the seed), and the best

Each trial runs :func:`pivotctl.train.train` on one CPU and reports each periodic evaluation to Tune:
the metric is its success rate (maximised), the time its env step. ASHA stops the trials that trail at
its milestones (grace_period x reduction_factor^k env steps). A trial that starts again (after an error,
or on ``--resume``) continues its run folder from its last checkpoint; a finished one is not trained again.

``--resume`` does not restore Ray Tune's own state, which is pickles (restoring them can run code, and
pivotctl loads no file that can): it runs the same grid afresh, and each trial first reports to Tune
the evaluations its run folder logged, up to its last checkpoint, so that the scheduler decides
again from what the trials had reached. Only the run folders, read as data, carry an experiment on.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import logging
import math
import os
import re
import reprlib
import shutil
import statistics
import threading
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

from annotated_types import Interval, MinLen

from pivotctl import caps, files, jsonout, settings
from pivotctl.errors import InputError
from pivotctl.presets import PRESETS, Steps, TrainConfig, too_many_intervals
from pivotctl.presets import preset as make_preset
from pivotctl.specs import SpecError, check_demonstrations
from pivotctl.tables import TABLE, read_toml, validated

if TYPE_CHECKING:
    from pivotctl.evaluation import Summary
    from pivotctl.runs import EnvSpec

TRIAL_RETRIES = 1
"""Starts of a failed trial (its worker died, or training raised) beyond the first, each continuing
its run folder from its last checkpoint; ``--resume`` starts any that failed again."""
LOCK_WAIT_S = 30.0
"""Longest wait of a trial for its run folder's lock (held by a stopping worker of an interrupted run)."""
NAME_MAX = 100
"""Longest trial folder name spelt from its values; longer (or clashing) names become ``trial000``..."""

METRIC, TIME = "success_rate", "step"
EXPERIMENT, TRIALS, STATE, SUMMARY = "experiment.json", "trials", "tune", "summary.json"
UNSET_ENV_FIELDS = ("target_range", "init_noise")
"""The env's fields a tune file leaves at their defaults, and ``experiment.json`` leaves out."""
SEED = "seed"

SETTINGS = tuple(name for name in settings.HINTS if name != "total_steps")
"""The TrainConfig fields a tune file may fix or search (``total_steps`` is the file's ``steps``)."""


Outcome = tuple[bool, str | None]
"""What Tune says of a trial: whether it saw the trial end (finished, or stopped by the scheduler), and its error."""


class TuneConfigError(InputError):
    """A tune file, or an experiment folder, that cannot be used."""


Name = Annotated[str, MinLen(1)]
Seed = Annotated[int, Interval(ge=0, le=caps.SEED_MAX)]


@dataclass(frozen=True)
class EnvTable:
    """A tune file's ``[env]``: what the trials' env changes of the default env (:class:`pivotctl.specs.Overrides`,
    checked by :func:`pivotctl.specs.resolve_spec`); the scene and robot files are relative to the tune file."""

    __pydantic_config__ = TABLE

    part: Name | None = None
    backend: Name | None = None
    actuator: Name | None = None
    observation: Name | None = None
    smoothing: Name = "none"
    robot: Name | None = None
    scene: Name | None = None


@dataclass(frozen=True)
class SchedulerTable:
    """A tune file's ``[scheduler]``: ASHA's milestones."""

    __pydantic_config__ = TABLE

    grace_period: Steps | None = None
    """Env steps to the first milestone (at most ``max_t``); None: the longest ``eval_every`` of the trials."""
    max_t: Steps | None = None
    """Env steps of the last (at most the file's ``steps``); None: the file's ``steps``."""
    reduction_factor: Annotated[int, Interval(ge=2, le=caps.REDUCTION_FACTOR_MAX)] = 2


@dataclass(frozen=True)
class TuneFile:
    """A tune file's tables as it gives them. Its ``[train]`` and ``[search]`` hold TrainConfig fields, checked
    one by one against their declarations (:func:`pivotctl.settings.check`); the rules that relate several
    values are :func:`load_experiment`'s."""

    __pydantic_config__ = TABLE

    preset: str = "default"
    steps: Steps | None = None
    """Env steps per trial; None: the preset's ``total_steps``."""
    env: EnvTable = field(default_factory=EnvTable)
    train: dict[str, Any] = field(default_factory=dict)
    """Settings every trial takes."""
    scheduler: SchedulerTable = field(default_factory=SchedulerTable)
    search: dict[str, Annotated[list[Any], MinLen(1)]] | None = None
    """Values to try per setting (and ``seed``); a tune file must have it."""


@dataclass(frozen=True)
class Trial:
    """One point of the grid: its folder name and its search values (the seed last)."""

    name: str
    values: dict[str, Any]

    @property
    def config(self) -> dict[str, Any]:
        """The search values but the seed: what trials of the same configuration share."""
        return {key: value for key, value in self.values.items() if key != SEED}


@dataclass(frozen=True)
class Experiment:
    """A tune file, checked: the base preset and env, the steps per trial, fixed and searched settings, ASHA's."""

    preset: str
    steps: int
    env: EnvSpec
    """The env every trial trains in."""
    fixed: dict[str, Any]
    """Settings every trial takes (the ``[train]`` table), TOML values (lists for tuples)."""
    search: dict[str, list[Any]]
    """Values to try per setting, the seeds last: every combination is a trial."""
    grace_period: int
    max_t: int
    reduction_factor: int

    def trials(self) -> list[Trial]:
        """Every combination of the search values, in the file's order (the last setting varying fastest)."""
        combos = [dict(zip(self.search, values, strict=True)) for values in itertools.product(*self.search.values())]
        names = [",".join(f"{key}={_text(value)}" for key, value in combo.items()) for combo in combos]
        if len(set(names)) < len(names) or max(map(len, names)) > NAME_MAX:
            names = [f"trial{i:03d}" for i in range(len(combos))]
        return [Trial(name, combo) for name, combo in zip(names, combos, strict=True)]

    def train_config(self, values: dict[str, Any]) -> TrainConfig:
        """The preset with the fixed settings, then a trial's search values, and the steps per trial.

        Unless set, ``checkpoint_every`` is the trial's ``eval_every``: Tune stops and interrupts trials
        at the reports of their evaluations, and a trial that starts again then goes on from the
        evaluation before, not from further back.
        """
        chosen = self.fixed | {key: value for key, value in values.items() if key != SEED}
        tuples = {key: tuple(value) if isinstance(value, list) else value for key, value in chosen.items()}
        config = make_preset(self.preset, **tuples, total_steps=self.steps)
        if "checkpoint_every" not in chosen:
            config = dataclasses.replace(config, checkpoint_every=config.eval_every)
        return config

    def to_dict(self) -> dict[str, Any]:
        """The experiment as JSON data (what ``experiment.json`` holds). Its env leaves out the target range
        and start noise, which a tune file cannot set, so that a folder written before the env held them
        still resumes."""
        data = json.loads(jsonout.dumps(dataclasses.asdict(self)))
        data["env"] = {key: value for key, value in data["env"].items() if key not in UNSET_ENV_FIELDS}
        return data


def _text(value: Any) -> str:
    """A search value as it reads in a folder name: floats exactly, list items joined by x."""
    if isinstance(value, list):
        return "x".join(_text(item) for item in value)
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return repr(value)
    return re.sub(r"[^A-Za-z0-9._-]", "_", str(value))


def load_experiment(path: Path) -> Experiment:
    """The experiment the tune file at ``path`` describes, every key and value checked (TOML read as data):
    the file's shape against :class:`TuneFile`, then the rules that relate several values."""
    tables: TuneFile = validated(TuneFile, read_toml(path, "tune file", TuneConfigError), str(path), TuneConfigError)
    base = tables.preset
    if base not in PRESETS:
        raise TuneConfigError(f"preset in {path} must be one of {', '.join(PRESETS)}, got {reprlib.repr(base)}")
    steps = PRESETS[base].total_steps if tables.steps is None else tables.steps
    env = _env(tables.env, path.parent)
    parts = env.scene.parts
    fixed = {name: _setting(f"train.{_known_setting(name, 'train', path)}", name, value, parts, path)
             for name, value in tables.train.items()}
    search = _search(tables.search, path, parts)
    both = sorted(fixed.keys() & search.keys())
    if both:
        raise TuneConfigError(f"{', '.join(both)} in both [train] and [search] of {path}; give each in one of them")
    trials = math.prod(len(values) for values in search.values())
    if trials > caps.TRIALS_MAX:
        raise TuneConfigError(f"[search] in {path} makes {trials:,} trials; at most {caps.TRIALS_MAX:,}")
    draft = Experiment(base, steps, env, fixed, search, 1, steps, 2)
    configs = [draft.train_config(trial.values) for trial in draft.trials()]
    for config in configs:
        _check_trial(config, env, path)
    scheduler = tables.scheduler
    max_t = steps if scheduler.max_t is None else scheduler.max_t
    if max_t > steps:
        raise TuneConfigError(f"scheduler.max_t in {path} must be at most the steps per trial ({steps:,}), got {max_t}")
    grace = min(max(c.eval_every for c in configs), max_t) if scheduler.grace_period is None else scheduler.grace_period
    if grace > max_t:
        raise TuneConfigError(f"scheduler.grace_period in {path} must be at most scheduler.max_t ({max_t:,}), got {grace}")
    return dataclasses.replace(draft, grace_period=grace, max_t=max_t, reduction_factor=scheduler.reduction_factor)


def _env(table: EnvTable, folder: Path) -> EnvSpec:
    """The env of the ``[env]`` table (:func:`pivotctl.specs.resolve_spec`); scene and robot files are relative
    to the tune file's ``folder``."""
    from pivotctl.specs import Overrides, resolve_spec

    given = dataclasses.asdict(table)
    paths = {key: folder / given[key] for key in ("scene", "robot") if given[key] is not None}
    try:
        return resolve_spec(None, Overrides(**given | paths))
    except SpecError as exc:
        raise TuneConfigError(f"[env] {exc}") from None


def _search(table: dict[str, list[Any]] | None, path: Path, parts: Collection[str]) -> dict[str, list[Any]]:
    """The ``[search]`` table: a list of distinct values per setting, and the seeds (``[0]`` if not given) last."""
    if table is None:
        raise TuneConfigError(f"{path} has no [search] table: give lists of values to try, e.g. learning_rate = [1e-4, 3e-4]")
    if not table:
        raise TuneConfigError(f"[search] in {path} is empty: give lists of values to try, e.g. seed = [0, 1, 2]")
    search = {}
    for name, values in table.items():
        where = f"search.{name}"
        if name == SEED:
            if len(values) > caps.SEEDS_MAX:
                raise TuneConfigError(f"{where} in {path} lists {len(values)} seeds; at most {caps.SEEDS_MAX}")
            checked = validated(list[Seed], values, str(path), TuneConfigError, where)
        else:
            _known_setting(name, "search", path)
            checked = [_setting(f"{where}[{i}]", name, v, parts, path) for i, v in enumerate(values)]
        if len({json.dumps(v) for v in checked}) < len(checked):
            raise TuneConfigError(f"{where} in {path} lists a value twice, got {reprlib.repr(values)}")
        search[name] = checked
    return {key: value for key, value in search.items() if key != SEED} | {SEED: search.get(SEED, [0])}


def _known_setting(name: str, table: str, path: Path) -> str:
    """``name`` if a tune file's ``table`` may set it (a TrainConfig field but ``total_steps``)."""
    if name == "total_steps":
        raise TuneConfigError(f"{table}.total_steps in {path}: the steps per trial are the file's steps = N at its top")
    if name not in SETTINGS:
        raise TuneConfigError(f"unknown key {table}.{name} in {path} (known: {', '.join(SETTINGS)})")
    return name


def _setting(where: str, name: str, value: Any, parts: Collection[str], path: Path) -> Any:
    """``value`` for the TrainConfig field ``name``: of the field's type, in its range, a known choice or part."""
    try:
        checked = settings.check(where, name, value, str(path))
    except settings.SettingError as exc:
        raise TuneConfigError(str(exc)) from None
    if name in ("eval_parts", "train_backends"):
        _check_names(where, name, checked, parts, path)
    return checked


def _check_names(where: str, name: str, items: list[str], parts: Collection[str], path: Path) -> None:
    """The parts of ``eval_parts`` (the scene's) or the backends of ``train_backends`` (registered ones)."""
    from pivotctl import backends

    kind, known = ("part", sorted(parts)) if name == "eval_parts" else ("backend", backends.names())
    for item in items:
        if item not in known:
            raise TuneConfigError(f"{where} in {path} names {kind} {item!r}; choose from {', '.join(known)}")


def _check_trial(config: TrainConfig, env: EnvSpec, path: Path) -> None:
    """What a trial's whole config must satisfy: as many evaluations and checkpoints as ``pivotctl train``
    allows, and demonstrations only with the scripted teacher's position actuator."""
    if (excess := too_many_intervals(config)) is not None:
        name, every = excess
        raise TuneConfigError(f"{name} {every} makes more than {caps.INTERVALS_MAX} of them in {config.total_steps} steps")
    try:
        check_demonstrations(config.demos, env)
    except SpecError as exc:
        raise TuneConfigError(f"{path}: {exc}") from None


def check_folder(experiment: Experiment, out: Path, resume: bool) -> None:
    """Refuse ``out`` unless it is new (a fresh experiment) or, with ``resume``, holds this same experiment."""
    record = out / EXPERIMENT
    if not resume:
        if record.exists() or (out / STATE).exists():
            raise TuneConfigError(f"{out} already holds an experiment; continue it with --resume or choose another --out")
        return
    if not record.is_file():
        raise TuneConfigError(f"{out} holds no experiment to resume (no {EXPERIMENT})")
    recorded = files.read_json(record, caps.EXPERIMENT_BYTES_MAX, "experiment record", TuneConfigError)
    if not isinstance(recorded, dict) or recorded.get("experiment") != experiment.to_dict():
        raise TuneConfigError(f"the tune file differs from the experiment in {out} (see {record}); resume with the "
                              "file that made it, or choose another --out")


def run(experiment: Experiment, out: Path, command: list[str], address: str | None = None,
        resume: bool = False, progress: bool = False) -> dict[str, Any]:
    """Run the experiment in ``out`` (with ``resume``, continue it), on the Ray at ``address`` or a local one;
    its summary, also written to ``out/summary.json``.

    ``command`` is recorded in each trial's run file. A resumed experiment whose trials all ended
    without an error is summarised again, without starting Ray. With ``progress``, a progress bar on
    stderr counts the trials that ended and shows the best success reported so far.
    """
    from pivotctl import cluster, runs

    out = out.absolute()
    check_folder(experiment, out, resume)
    outcomes = _previous_outcomes(out) if resume else None
    if outcomes is None:
        if not resume:
            (out / TRIALS).mkdir(parents=True, exist_ok=True)
            record = {"experiment": experiment.to_dict(), "command": command}
            (out / EXPERIMENT).write_text(jsonout.dumps(record, indent=2))
        with cluster.session(address), _quiet_tune():
            outcomes = _fit(experiment, out, command, resume, progress)
    summary = summarize(experiment, out, outcomes)
    runs.atomic_write(out / SUMMARY, lambda tmp: tmp.write_text(jsonout.dumps(summary, indent=2)))
    return summary


def _fit(experiment: Experiment, out: Path, command: list[str], resume: bool, progress: bool) -> dict[str, Outcome]:
    """Tune's run of the trials; the outcome per trial name. With ``resume``, the trials go on from
    their run folders (see the module's docstring)."""
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler

    trainable = tune.with_resources(tune.with_parameters(_trial, experiment=experiment, out=str(out), command=command),
                                    {"cpu": 1})
    if resume:
        shutil.rmtree(out / STATE, ignore_errors=True)  # the last run's working state: replaced, never unpickled
    scheduler = ASHAScheduler(time_attr=TIME, max_t=experiment.max_t, grace_period=experiment.grace_period,
                              reduction_factor=experiment.reduction_factor)
    space = {"trial": tune.grid_search([dataclasses.asdict(trial) for trial in experiment.trials()])}
    tuner = tune.Tuner(
        trainable, param_space=space,
        tune_config=tune.TuneConfig(metric=METRIC, mode="max", scheduler=scheduler, reuse_actors=False,
                                    trial_name_creator=_trial_name, trial_dirname_creator=_trial_name),
        run_config=tune.RunConfig(name=STATE, storage_path=str(out), verbose=0,
                                  callbacks=[_progress(len(experiment.trials()))] if progress else None,
                                  failure_config=tune.FailureConfig(max_failures=TRIAL_RETRIES)),
    )
    outcomes = {}
    for result in tuner.fit():
        if result.config:  # a trial the interrupted run never started has none
            error = None if result.error is None else _last_line(str(result.error))
            outcomes[result.config["trial"]["name"]] = (bool(result.metrics.get("done")), error)
    return outcomes


def _progress(trials: int) -> Any:
    """A Tune callback, run in this process: a progress bar of the trials that ended, with the best success so far."""
    from ray import tune
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    class TrialProgress(tune.Callback):
        def setup(self, **info: Any) -> None:
            columns = (TextColumn("[bold]trials"), BarColumn(bar_width=24), MofNCompleteColumn(),
                       TextColumn("best {task.fields[best]}"), TimeElapsedColumn())
            self.bar = Progress(*columns, console=Console(stderr=True))
            self.task = self.bar.add_task("trials", total=trials, best="-")
            self.best: float | None = None
            self.bar.start()

        def on_trial_result(self, iteration: int, trials: list, trial: Any, result: dict, **info: Any) -> None:
            if METRIC in result and (self.best is None or result[METRIC] > self.best):
                self.best = result[METRIC]
                self.bar.update(self.task, best=f"{self.best:.0%}")

        def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
            self.bar.advance(self.task)

        def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
            self.bar.advance(self.task)

        def on_experiment_end(self, trials: list, **info: Any) -> None:
            self.bar.stop()

    return TrialProgress()


def _trial_name(trial: Any) -> str:
    """Tune's name and folder for a trial: its run folder's name."""
    return trial.config["trial"]["name"]


def _last_line(text: str) -> str:
    """The last line of an error's text (the exception itself, after Ray's traceback), shortened."""
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    line = lines[-1] if lines else text
    return line if len(line) <= 300 else line[:297] + "..."


@contextlib.contextmanager
def _quiet_tune() -> Iterator[None]:
    """Ray Tune without its own printing: no progress tables on stdout (where --json prints), no log lines."""
    saved = os.environ.get("RAY_AIR_NEW_OUTPUT")
    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"  # the older reporter, which verbose=0 silences
    loggers = [logging.getLogger(name) for name in ("ray.tune", "ray.train", "ray.air")]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels, strict=True):
            logger.setLevel(level)
        if saved is None:
            os.environ.pop("RAY_AIR_NEW_OUTPUT", None)
        else:
            os.environ["RAY_AIR_NEW_OUTPUT"] = saved


def _trial(config: dict[str, Any], experiment: Experiment, out: str, command: list[str]) -> None:
    """One trial, in its Ray worker: train its run folder, or continue it from its last checkpoint, and
    report each periodic evaluation to Tune.

    Tune stops a trial (its scheduler's decision, or the experiment's end) by raising SystemExit in
    the report it is waiting on, and then ends its worker. The trial waits for that end there, so that
    its run folder stays as the report left it: train() would take the exit for a failure, and remove
    a new run that has no checkpoint yet. The final evaluation is reported only once the run is saved
    and marked finished, so that a stop on it costs nothing.
    """
    from ray import tune
    from rich.console import Console

    from pivotctl import runs
    from pivotctl.train import train

    trial = Trial(**config["trial"])
    run_dir = Path(out) / TRIALS / trial.name
    train_config = experiment.train_config(trial.values)

    def report(step: int, success_rate: float) -> None:
        try:
            tune.report({METRIC: success_rate, TIME: step})
        except SystemExit:
            threading.Event().wait()  # until Tune ends this worker (this thread is a daemon)

    def on_evaluation(step: int, summary: Summary) -> None:
        if step < train_config.total_steps:
            report(step, summary.success_rate)

    if _run_status(run_dir) == "finished":
        for step, success_rate in read_evaluations(run_dir):  # what it reached, for the scheduler to decide again
            report(step, success_rate)
        return
    _wait_for_lock(run_dir)
    checkpoint = runs.latest_checkpoint(run_dir)
    if checkpoint is not None:  # a trial that starts again: what it logged up to its checkpoint first
        for step, success_rate in read_evaluations(run_dir):
            if step <= checkpoint[0]:
                report(step, success_rate)
    train(experiment.env, experiment.preset, train_config, trial.values[SEED], run_dir,
          resume=checkpoint is not None, console=Console(quiet=True), command=command, on_evaluation=on_evaluation)
    evaluations = read_evaluations(run_dir)
    if evaluations:
        report(evaluations[-1][0], evaluations[-1][1])


def _wait_for_lock(run_dir: Path) -> None:
    """Wait up to :data:`LOCK_WAIT_S` for the run folder's lock, which the worker of an interrupted
    experiment's trial may hold for a moment after its driver ended (then train() refuses the folder)."""
    import time

    from pivotctl import runs

    deadline = time.monotonic() + LOCK_WAIT_S
    while run_dir.is_dir() and time.monotonic() < deadline:
        try:
            with runs.RunLock(run_dir):
                return
        except runs.RunError:
            time.sleep(0.5)


def _run_status(run_dir: Path) -> str | None:
    """The status in a trial's run file, or None if it has none yet."""
    from pivotctl import runs

    if not (run_dir / runs.RUN_FILE).is_file():
        return None
    return runs.read_run_file(run_dir).get("status")


def read_evaluations(run_dir: Path) -> list[tuple[int, float]]:
    """(step, success rate) of each periodic evaluation logged in a run folder, in order."""
    from pivotctl.plots import evaluation_success

    return [(int(step), float(success)) for step, success in zip(*evaluation_success(run_dir), strict=True)]


def _previous_outcomes(out: Path) -> dict[str, Outcome] | None:
    """The trials' outcomes in the summary of an experiment that ended with none unfinished or failed, else None."""
    try:
        summary = files.read_json(out / SUMMARY, caps.EXPERIMENT_BYTES_MAX, "experiment summary", InputError)
        trials = summary["trials"]
        if all(t["status"] in ("finished", "stopped") for t in trials):
            return {t["name"]: (True, None) for t in trials}
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return None


def summarize(experiment: Experiment, out: Path, outcomes: dict[str, Outcome]) -> dict[str, Any]:
    """Per trial (from its run folder, and ``outcomes``: whether Tune saw it end, its error) its values,
    status, best and last success and steps; per configuration the mean and spread of its trials' best
    success over seeds; and the best configuration (highest mean) and trial."""
    trials = [_trial_summary(trial, out / TRIALS / trial.name, outcomes.get(trial.name, (False, None)))
              for trial in experiment.trials()]
    groups = _configurations(trials)
    scored = [g for g in groups if g["success_mean"] is not None]
    best_trial = max((t for t in trials if t["best_success"] is not None), key=lambda t: t["best_success"], default=None)
    return {
        "experiment": str(out), "preset": experiment.preset, "steps": experiment.steps, "metric": METRIC,
        "scheduler": {"name": "ASHA", "time_attr": TIME, "grace_period": experiment.grace_period,
                      "max_t": experiment.max_t, "reduction_factor": experiment.reduction_factor},
        "complete": all(t["status"] != "unfinished" for t in trials),
        "trials": trials, "configs": groups,
        "best_config": max(scored, key=lambda g: g["success_mean"]) if scored else None,
        "best_trial": best_trial["name"] if best_trial else None,
    }


def _trial_summary(trial: Trial, run_dir: Path, outcome: Outcome) -> dict[str, Any]:
    """One trial's line of the summary. Its status: ``error`` if Tune says so, ``finished`` if its run is,
    ``stopped`` (by the scheduler) if Tune saw it end before, else ``unfinished`` (the experiment was cut)."""
    from pivotctl import runs

    ended, error = outcome
    finished = _run_status(run_dir) == "finished"
    evaluations = read_evaluations(run_dir)
    policy = run_dir / (runs.POLICY if finished else runs.BEST)
    return {
        "name": trial.name, "run_dir": str(run_dir), "config": trial.config, "seed": trial.values[SEED],
        "status": "error" if error else "finished" if finished else "stopped" if ended else "unfinished",
        "error": error, "evaluations": len(evaluations),
        "best_success": max((success for _, success in evaluations), default=None),
        "last_success": evaluations[-1][1] if evaluations else None,
        "steps": evaluations[-1][0] if evaluations else 0,
        "policy": str(policy) if policy.is_file() else None,
    }


def _configurations(trials: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The trials grouped by their values but the seed, in order, with the mean and sample standard
    deviation of their best success (over the trials evaluated at least once; None for none, or one)."""
    groups: dict[str, dict[str, Any]] = {}
    for t in trials:
        group = groups.setdefault(json.dumps(t["config"]), {"config": t["config"], "trials": [], "seeds": [], "best": []})
        group["trials"].append(t["name"])
        group["seeds"].append(t["seed"])
        if t["best_success"] is not None:
            group["best"].append(t["best_success"])
    return [{"config": g["config"], "trials": g["trials"], "seeds": g["seeds"], "evaluated": len(g["best"]),
             "success_mean": statistics.fmean(g["best"]) if g["best"] else None,
             "success_std": statistics.stdev(g["best"]) if len(g["best"]) > 1 else None} for g in groups.values()]
