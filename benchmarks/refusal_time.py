"""Refusal time: each bad input of the corpus in ``tests/pivotctl/test_refusals.py``, refused by a fresh ``pivotctl``.

Each refusal is run ``--repeats`` times as a fresh process, interleaved with ``python -c pass``, and the
median wall time is kept; the ratio is a refusal's median over that of ``python -c pass``, measured in the
same run. Every refusal must exit with code 2. Two references run beside them: ``pivotctl --help``, the
command line's own start (typer and pivotctl's light modules), which no refusal can undercut,
and ``python -c "import torch"``, less than a refusal cost while it waited for torch, and the measure of the
machine's speed that ``benchmarks/startup.py`` uses. Goal (issue 27): every refusal under 0.5 s. The test
module checks that none imports a heavy module; this times them.

    python benchmarks/refusal_time.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import importlib.util
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CORPUS = REPO / "tests" / "pivotctl" / "test_refusals.py"
GOAL_S = 0.5
BASELINE = "python -c pass"
HELP = "pivotctl --help"
TORCH = "python -c 'import torch'"


def seconds(argv: list[str], code: int) -> float:
    """Wall time of one run of ``argv`` in the repository (its output discarded; it must exit with ``code``)."""
    start = time.perf_counter()
    result = subprocess.run(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    elapsed = time.perf_counter() - start
    if result.returncode != code:
        sys.exit(f"{' '.join(argv)} exited {result.returncode}, not {code}: {result.stderr.strip()}")
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    pivotctl = shutil.which("pivotctl") or sys.exit("pivotctl is not on PATH; install the project first")
    spec = importlib.util.spec_from_file_location("test_refusals", CORPUS)
    corpus = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(corpus)
    with tempfile.TemporaryDirectory() as folder:
        values = corpus.inputs(Path(folder))
        cases = {BASELINE: ([sys.executable, "-c", "pass"], 0), TORCH: ([sys.executable, "-c", "import torch"], 0),
                 HELP: ([pivotctl, "--help"], 0)}
        cases |= {name: ([pivotctl, *corpus.command_line(name, values)], 2) for name in corpus.REFUSALS}
        times: dict[str, list[float]] = {name: [] for name in cases}
        for _ in range(args.repeats):
            for name, (argv, code) in cases.items():
                times[name].append(seconds(argv, code))
    medians = {name: statistics.median(t) for name, t in times.items()}
    baseline, torch, start = medians.pop(BASELINE), medians.pop(TORCH), medians.pop(HELP)
    print(f"machine: {platform.machine()} python {platform.python_version()}; median of {args.repeats} fresh processes")
    print(f"{BASELINE:40s} {baseline * 1000:6.0f} ms")
    for name, median in {TORCH: torch, HELP: start, **medians}.items():
        print(f"{name:40s} {median * 1000:6.0f} ms   {median / baseline:5.1f} x {BASELINE}")
    slowest = max(medians, key=medians.__getitem__)
    met = sum(median < GOAL_S for median in medians.values())
    print(f"slowest refusal {slowest!r}: {medians[slowest] * 1000:.0f} ms, {medians[slowest] / start:.2f} x {HELP}")
    print(f"refused under {GOAL_S:g} s: {met} of {len(medians)} (goal: all): {'met' if met == len(medians) else 'not met'}")


if __name__ == "__main__":
    main()
