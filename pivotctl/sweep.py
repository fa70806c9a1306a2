"""Evaluation sweeps: every target x part x backend, many seeded runs each, in worker processes.

Each cell's seeds depend only on the sweep's seed and the cell's place in the sweep, so the results
do not depend on how many workers share the cells.

The targets and the cells are made here with light modules alone, so that ``pivotctl eval`` refuses a bad
sweep before it imports numpy, gymnasium, rerun, torch or the simulators, which only running a cell and
summing up its results need.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import reprlib
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from functools import lru_cache
from multiprocessing.sharedctypes import Synchronized
from pathlib import Path
from queue import SimpleQueue
from typing import TYPE_CHECKING

from pivotctl import caps
from pivotctl.errors import InputError
from pivotctl.lists import comma_items, refuse_repeats
from pivotctl.tunings import SCRIPTED

if TYPE_CHECKING:
    from pivotctl.env import PivotEnv
    from pivotctl.policy import LearnedPolicy
    from pivotctl.recording import RolloutTrace
    from pivotctl.rollout import RolloutResult
    from pivotctl.runs import EnvSpec
    from pivotctl.scene import Scene

_SEEDS_PER_CELL = 100_000


class SweepError(InputError):
    """A sweep that cannot be run as asked."""


def parse_targets(text: str) -> list[float]:
    """Targets from ``start:stop:step`` (stop included when on the grid) or a comma-separated list (as every
    list is, :mod:`pivotctl.lists`): finite numbers, at most :data:`pivotctl.caps.TARGETS_MAX` of them (counted
    before any is made)."""
    usage = f"bad --targets {reprlib.repr(text)}: give start:stop:step with step > 0, or a list like -20,0,20"
    if ":" in text:
        numbers = _finite(text.split(":"))
        if numbers is None or len(numbers) != 3 or numbers[2] <= 0 or numbers[1] < numbers[0]:
            raise SweepError(usage)
        start, stop, step = numbers
        span = (stop - start) / step  # may overflow to inf, which the count check refuses
        _check_count(text, span + 1)
        return [round(start + i * step, 9) for i in range(math.floor(span + 1e-9) + 1)]
    _check_count(text, text.count(",") + 1)
    values = _finite(comma_items(text, "--targets"))
    if not values:
        raise SweepError(usage)
    refuse_repeats(values, text, "--targets", show="{:g}".format)
    return values


def _finite(texts: Sequence[str]) -> list[float] | None:
    """``texts`` as finite numbers, or None if one is not."""
    try:
        values = [float(x) for x in texts]
    except ValueError:
        return None
    return values if all(math.isfinite(v) for v in values) else None


def _check_count(text: str, count: float) -> None:
    """Refuse a sweep of more than :data:`pivotctl.caps.TARGETS_MAX` targets, before they are made."""
    if count > caps.TARGETS_MAX:
        raise SweepError(f"--targets {reprlib.repr(text)} gives more than {caps.TARGETS_MAX:,} targets, the most "
                         "one sweep runs")


@dataclass(frozen=True)
class Cell:
    """One target in one env (its part and backend in ``spec``), run ``runs`` times from seed ``seed`` on."""

    policy: str
    spec: EnvSpec
    target: float
    runs: int
    seed: int
    record: str | None = None
    """Folder to record this cell's rollouts to (one ``.rrd`` file per cell), or None."""
    record_every: int = 1
    """Record runs 0, K, 2K, ... of the cell."""
    believed: Scene | None = None
    """The scene the controller believes (the scripted controller's tuning, and the part a learned
    policy is told it holds), where it differs from the evaluated one; None: the evaluated scene."""

    @property
    def prefix(self) -> str:
        """Where the cell's rollouts lie in a recording."""
        return f"eval/{self.spec.backend}/part{self.spec.part}/target{self.target:g}"

    @property
    def recording(self) -> str:
        """The name of the cell's file in the ``record`` folder."""
        return f"{self.spec.backend}-part{self.spec.part}-target{self.target:g}.rrd"


@dataclass(frozen=True)
class CellResult:
    """What the runs of one cell did. Errors in degrees."""

    backend: str
    part: str
    target: float
    runs: int
    success_rate: float
    drop_rate: float
    error_mean: float
    """Mean final error theta_part - theta_tgt."""
    error_std: float
    abs_error_mean: float
    steps_to_success: float | None
    """Mean episode length of the successful runs."""

    @classmethod
    def of(cls, cell: Cell, results: Sequence[RolloutResult]) -> CellResult:
        import numpy as np

        errors = np.array([r.final_error for r in results])
        wins = [r.steps for r in results if r.success]
        return cls(backend=cell.spec.backend, part=cell.spec.part, target=cell.target, runs=len(results),
                   success_rate=float(np.mean([r.success for r in results])),
                   drop_rate=float(np.mean([r.dropped for r in results])),
                   error_mean=float(errors.mean()), error_std=float(errors.std()),
                   abs_error_mean=float(np.abs(errors).mean()),
                   steps_to_success=float(np.mean(wins)) if wins else None)


@lru_cache(maxsize=4)
def _policy(path: str) -> LearnedPolicy:
    from pivotctl.policy import load_policy

    return load_policy(path)


def run_cell(cell: Cell) -> CellResult:
    """Run one cell (in whichever process)."""
    from pivotctl.evaluation import evaluate
    from pivotctl.recording import Recording
    from pivotctl.rollout import rollout
    from pivotctl.scripted import ScriptedController

    recording = None
    if cell.record is not None:
        recording = Recording(Path(cell.record) / cell.recording, f"{cell.prefix}/run0")
    scene = cell.spec.scene

    def trace(i: int) -> RolloutTrace | None:
        if recording is None or i % cell.record_every:
            return None
        return recording.trace(f"{cell.prefix}/run{i}", scene, cell.spec.part)

    try:
        if cell.policy == SCRIPTED:
            env: PivotEnv = cell.spec.make()
            controller = ScriptedController.for_env(env, cell.believed)
            results = [rollout(env, controller, cell.target, seed=cell.seed + i, trace=trace(i)) for i in range(cell.runs)]
            env.close()
        else:
            results = evaluate(lambda: cell.spec.make(believed=cell.believed), _policy(cell.policy).act_batch,
                               [cell.target], cell.runs, seed=cell.seed, trace=trace)
    finally:
        if recording is not None:
            recording.close()
    return CellResult.of(cell, results)


def cells(policy: str, spec: EnvSpec, backends: Sequence[str], parts: Sequence[str], targets: Sequence[float],
          runs: int, seed: int, record: str | None = None, record_every: int = 1,
          believed: Scene | None = None) -> list[Cell]:
    """The sweep's cells: ``spec`` on each backend and part, each cell with seeds of its own; at most
    :data:`pivotctl.caps.CELLS_MAX` of them (:class:`SweepError`, before any is made)."""
    count = len(backends) * len(parts) * len(targets)
    if count > caps.CELLS_MAX:
        raise SweepError(f"the sweep has {count:,} cells (backends x parts x targets); at most {caps.CELLS_MAX:,} "
                         "are run at once")
    grid = [(b, p, t) for b in backends for p in parts for t in targets]
    return [Cell(policy, dataclasses.replace(spec, backend=b, part=p), t, runs, seed + i * _SEEDS_PER_CELL,
                 record=record, record_every=record_every, believed=believed) for i, (b, p, t) in enumerate(grid)]


def sweep(todo: Sequence[Cell], workers: int = 1,
          on_result: Callable[[int, CellResult], None] | None = None) -> list[CellResult]:
    """Run ``todo`` on ``workers`` processes, this one among them; results in the order of ``todo``.

    This process runs cells too, so only ``workers - 1`` are spawned, and it starts at once while they
    import torch and load the policy. Every process takes the next cell not yet taken when it is free
    (a shared counter, not cells handed out ahead), so none sits idle while another has cells queued.
    ``on_result(i, result)`` is called here once per cell, ``i`` its index in ``todo``, as cells finish:
    this process's at once, a worker's when this process is between cells. On an error (a cell's, the
    callback's, Ctrl-C) the workers take no more cells and the error is raised once theirs are done.

    Workers are spawned, not forked: a child forked from a process whose torch thread pool has run
    can wait forever on that pool's locks.
    """
    results: dict[int, CellResult] = {}

    def finished(i: int, result: CellResult) -> None:
        results[i] = result
        if on_result is not None:
            on_result(i, result)

    spawned = min(workers, len(todo)) - 1
    if spawned < 1:
        for i, cell in enumerate(todo):
            finished(i, run_cell(cell))
        return [results[i] for i in range(len(todo))]
    context = multiprocessing.get_context("spawn")
    taken = context.Value("q", 0)
    pool = ProcessPoolExecutor(spawned, mp_context=context, initializer=_share, initargs=(todo, taken))
    try:
        pending = {pool.submit(_run_next) for _ in todo}  # enough calls for the workers to take every cell
        done: SimpleQueue[Future] = SimpleQueue()
        for call in pending:
            call.add_done_callback(done.put)
        while (i := _take(taken, len(todo))) is not None:
            finished(i, run_cell(todo[i]))
            while not done.empty():
                call = done.get()
                pending.discard(call)
                _collect([call], finished)
        _collect(as_completed({c for c in pending if not c.cancel()}), finished)  # calls not begun would take nothing
    except BaseException:
        with taken.get_lock():
            taken.value = len(todo)  # the workers take no more cells
        pool.shutdown(cancel_futures=True)
        raise
    pool.shutdown()  # all results are in; waiting here, not at exit, where Python 3.11's wakeup of a pool shut down
    # without waiting can race its own closing and print 'Exception ignored ... Bad file descriptor'
    return [results[i] for i in range(len(todo))]


def _take(taken: Synchronized, count: int) -> int | None:
    """The index of the next cell no process has taken yet, or None when all are taken."""
    with taken.get_lock():
        i = taken.value
        if i >= count:
            return None
        taken.value = i + 1
    return i


_shared: tuple[Sequence[Cell], Synchronized] | None = None
"""In a worker: the sweep's cells and its counter of cells taken (given once, when the worker starts)."""


def _share(todo: Sequence[Cell], taken: Synchronized) -> None:
    """Pool initializer: keep the sweep's cells and counter in the worker; a counter can only be passed at start."""
    global _shared
    _shared = (todo, taken)


def _run_next() -> tuple[int, CellResult] | None:
    """In a worker: run the next cell not yet taken, with its index; None when all are taken."""
    assert _shared is not None, "called outside a sweep's worker"
    todo, taken = _shared
    i = _take(taken, len(todo))
    return None if i is None else (i, run_cell(todo[i]))


def _collect(done: Iterable[Future], finished: Callable[[int, CellResult], None]) -> None:
    """Hand on the results of workers' finished calls (raising a worker's error here)."""
    for future in done:
        if (outcome := future.result()) is not None:
            finished(*outcome)


def summary(results: Sequence[CellResult]) -> dict:
    """Overall, per-backend and per-part success; across backends the gap between their success
    rates and the mean per-cell gap, in percentage points."""
    import numpy as np

    def rate(rows: Sequence[CellResult]) -> float:
        return float(np.average([r.success_rate for r in rows], weights=[r.runs for r in rows]))

    per_backend = {b: rate([r for r in results if r.backend == b]) for b in dict.fromkeys(r.backend for r in results)}
    report = {"success_rate": rate(results), "per_backend": per_backend,
              "per_part": {p: rate([r for r in results if r.part == p]) for p in dict.fromkeys(r.part for r in results)}}
    if len(per_backend) > 1:
        report["gap_pp"] = 100 * (max(per_backend.values()) - min(per_backend.values()))
        report["cell_gap_pp"] = _cell_gap(results)
    return report


def _cell_gap(results: Sequence[CellResult]) -> float:
    """Mean over the part x target cells of the spread of success between backends, in percentage points.

    The overall gap can hide backends that fail on different cells; this one cannot.
    """
    import numpy as np

    by_cell: dict[tuple[str, float], list[float]] = {}
    for r in results:
        by_cell.setdefault((r.part, r.target), []).append(r.success_rate)
    return float(100 * np.mean([max(rates) - min(rates) for rates in by_cell.values()]))
