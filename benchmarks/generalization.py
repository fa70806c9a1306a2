"""Generalization: policies on parts 1-3, a part outside the catalog and a lower friction, both simulators.

For each policy given, runs ``pivotctl eval`` on both backends in three cells: the nominal scene on
parts 1-3, ``examples/part4.toml`` (a 150 x 90 x 4 mm, 0.45 kg part) and ``examples/held_out.toml``
(that part and friction 0.6 on every part). Prints success per backend and part, the cross-simulator
gaps and a markdown table, and draws Fig. 4 for every policy in one figure (a row per policy) for
the nominal and the held-out cells. The generalization table and figures (docs/research-log/generalization.md) come from here.

    python benchmarks/generalization.py [--policy LABEL=PATH ...] [--runs 10] [--out docs]
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cross_simulator import evaluate  # the same sweep on both backends (benchmarks/ is on the path)

DEFAULT_POLICIES = ["paper-faithful=examples/policy-position-part1", "deploy=examples/policy-deploy"]
SETTINGS = {
    "nominal": ([], "1,2,3"),
    "part 4": (["--scene", "examples/part4.toml"], "4"),
    "friction 0.6": (["--scene", "examples/held_out.toml"], "1,2,3,4"),
}
"""Each evaluation: the scene options and the parts swept."""


def part_success(report: dict, backend: str, part: str) -> float:
    """Success rate of ``part`` on ``backend`` over the sweep's targets."""
    cells = [c for c in report["cells"] if c["backend"] == backend and c["part"] == part]
    return sum(c["success_rate"] for c in cells) / len(cells)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", action="append", help="LABEL=PATH (repeat)")
    parser.add_argument("--runs", type=int, default=10, help="runs per cell")
    parser.add_argument("--out", type=Path, default=Path("docs"), help="folder for the figures")
    args = parser.parse_args()
    policies = [p.split("=", 1) for p in (args.policy or DEFAULT_POLICIES)]
    print(f"machine: {platform.machine()} python {platform.python_version()}; {args.runs} runs per cell, "
          "targets -40:40:10, seed 0")
    work = Path(tempfile.mkdtemp(prefix="generalization-"))
    table = ["| policy | cell | backend | part 1 | part 2 | part 3 | part 4 |", "| --- | --- | --- | --- | --- | --- | --- |"]
    folders: dict[str, list[Path]] = {name: [] for name in SETTINGS}
    for i, (label, path) in enumerate(policies):
        for name, (options, parts) in SETTINGS.items():
            out = work / f"{i}-{name.replace(' ', '_')}"
            start = time.perf_counter()
            report = evaluate([path, *options], parts, args.runs, out)
            folders[name].append(out)
            s = report["summary"]
            print(f"{label}, {name} (parts {parts}, {time.perf_counter() - start:.0f} s): success {s['success_rate']:.1%}; "
                  + ", ".join(f"{b} {v:.1%}" for b, v in s["per_backend"].items())
                  + f"; gap {s['gap_pp']:.1f} pp overall, {s['cell_gap_pp']:.1f} pp per cell")
            for backend in s["per_backend"]:
                rates = {part: part_success(report, backend, part) for part in parts.split(",")}
                for part in rates:
                    rows = [c for c in report["cells"] if c["backend"] == backend and c["part"] == part]
                    print(f"  {backend:8s} part {part} ({rates[part]:.1%}): "
                          + "  ".join(f"{c['target']:+.0f}:{c['success_rate']:.0%}" for c in rows))
                cells = [f"{rates[p]:.1%}" if p in rates else "" for p in ("1", "2", "3", "4")]
                table.append(f"| {label} | {name} | {backend} | " + " | ".join(cells) + " |")
    print("\n".join(table))
    args.out.mkdir(parents=True, exist_ok=True)
    labels = [x for label, _ in policies for x in ("--label", label)]
    for name, figure in (("nominal", "fig4_compared.png"), ("friction 0.6", "fig4_held_out.png")):
        plot = ["pivotctl", "plot", *map(str, folders[name]), *labels, "--part", "all", "--out", str(args.out / figure),
                "--force"]  # the figure of the last run of this script, whoever drew it
        subprocess.run(plot, check=True, stdout=subprocess.DEVNULL)
    print(f"wrote {args.out / 'fig4_compared.png'} and {args.out / 'fig4_held_out.png'}; results in {work}")


if __name__ == "__main__":
    sys.exit(main())
