"""Robustness across simulators: policies swept over targets x parts in MuJoCo and PyBullet.

Runs ``pivotctl eval`` on both backends for each policy given (and the scripted baseline), prints
the success per backend and the cross-simulator gaps, and draws the paper's Fig. 3 (the policies
on part 1) and Fig. 4 (the first policy on parts 1-3). The cross-simulator table (docs/research-log/cross-simulator.md) and
figures come from this script.

    python benchmarks/cross_simulator.py [--policy LABEL=PATH ...] [--runs 10] [--out docs]
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

DEFAULT_POLICIES = ["learned, position=examples/policy-position-part1"]


class EvalError(RuntimeError):
    """``pivotctl eval`` refused or failed: its last line on stderr."""


def evaluate(source: list[str], parts: str, runs: int, out: Path, options: Sequence[str] = ()) -> dict:
    """One ``pivotctl eval`` sweep on both backends; its report. ``options`` follow the defaults (the
    10-degree grid, 2 workers), so they replace them: of a repeated option, the last wins."""
    command = ["pivotctl", "eval", *source, "--backend", "all", "--parts", parts, "--targets", "-40:40:10",
               "--runs", str(runs), "--workers", "2", *options, "--out", str(out), "--json"]
    done = subprocess.run(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if done.returncode:
        lines = [line for line in done.stderr.splitlines() if line.strip()]
        raise EvalError(lines[-1] if lines else f"pivotctl eval exited with {done.returncode}")
    return json.loads((out / "results.json").read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", action="append", help="LABEL=PATH; the first also gets the three-part sweep")
    parser.add_argument("--runs", type=int, default=10, help="runs per cell")
    parser.add_argument("--out", type=Path, default=Path("docs"), help="folder for the two figures")
    args = parser.parse_args()
    policies = [p.split("=", 1) for p in (args.policy or DEFAULT_POLICIES)]
    print(f"machine: {platform.machine()} python {platform.python_version()}; {args.runs} runs per cell, targets -40:40:10")
    work = Path(tempfile.mkdtemp(prefix="cross-sim-"))
    folders, labels = [], []
    for i, (label, path) in enumerate([*policies, ("scripted", None)]):
        source = ["--controller", "scripted"] if path is None else [path]
        parts = "1,2,3" if i == 0 else "1"
        start = time.perf_counter()
        report = evaluate(source, parts, args.runs, work / str(i))
        s = report["summary"]
        print(f"{label} (parts {parts}, {time.perf_counter() - start:.0f} s): success {s['success_rate']:.1%}; "
              + ", ".join(f"{b} {v:.1%}" for b, v in s["per_backend"].items())
              + f"; gap {s['gap_pp']:.1f} pp overall, {s['cell_gap_pp']:.1f} pp per cell; per part "
              + ", ".join(f"{p}: {v:.1%}" for p, v in s["per_part"].items()))
        for backend in s["per_backend"]:
            for part in s["per_part"]:
                rows = [c for c in report["cells"] if c["backend"] == backend and c["part"] == part]
                print(f"  {backend:8s} part {part}: " + "  ".join(f"{c['target']:+.0f}:{c['success_rate']:.0%}" for c in rows))
        folders.append(work / str(i))
        labels.append(label)
    args.out.mkdir(parents=True, exist_ok=True)
    fig3, fig4 = args.out / "fig3_error_vs_target.png", args.out / "fig4_parts.png"
    plot = ["pivotctl", "plot", *map(str, folders), *[x for label in labels for x in ("--label", label)], "--out", str(fig3),
            "--force"]  # the figure of the last run of this script, whoever drew it
    subprocess.run(plot, check=True, stdout=subprocess.DEVNULL)
    shutil.copy(folders[0] / "error_vs_target.png", fig4)
    print(f"wrote {fig3} and {fig4}; results in {work}")


if __name__ == "__main__":
    sys.exit(main())
