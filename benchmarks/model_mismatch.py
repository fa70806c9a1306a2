"""Model mismatch: a learned policy against the scripted controller when the cell is not the one believed.

Each mismatched cell scales the nominal cell's friction, part masses, part sizes or gains, in both
directions, some beyond the ranges `examples/randomized.toml` trains on. In every cell, through
ruckig smoothing (as a robot receives setpoints), on both simulators, parts 1-3, off-grid targets:

- the learned policy, told the nominal part (``--controller-scene`` of the nominal cell: a
  part-observing policy sees the declared mass and size, not the true ones);
- the scripted controller believing the nominal cell (its grip is tuned for the nominal mass and
  friction), the fair baseline;
- the scripted controller given the true cell (the oracle).

Prints success per controller, cell and backend; the learned policy's lead over the scripted
controller that believes the nominal cell over all cells, over those whose nominal grip is too loose
(:func:`load_factor` above 1) and the others, and on each simulator over the cells where that belief
costs the scripted controller (:data:`COSTS`), with the smallest lead among them; and a markdown
table. Draws the paper's Fig. 4 for the mismatched cells (``--plot``, default ``model_mismatch.png``
in the results folder): a panel per cell and simulator, four to a row (each cell's MuJoCo and
PyBullet panels side by side), each controller's final error against target (mean and standard
deviation over the runs and parts, pooled from the sweeps' ``results.json``), the success zone
shaded, targets with drops marked, each controller's success rate on that cell and simulator in the
legend.

    python benchmarks/model_mismatch.py [--policy examples/policy-deploy] [--runs 3] [--cells all] [--plot FILE.png]
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

from cross_simulator import evaluate  # the same sweep on both backends (benchmarks/ is on the path)

from pivotctl.plots import error_grid, pooled_over_parts

TARGETS = "-37,-29,-21,-13,-5,3,11,19,27,35"
"""Off the 10-degree grid that training evaluates on."""
NOMINAL = {"1": 0.82, "2": 0.38, "3": 1.27}
"""Part masses of the catalog, kg (the scene's defaults)."""
SIZES = {"1": (0.215, 0.12), "2": (0.12, 0.10), "3": (0.18, 0.22)}
"""Part length and width of the catalog, m."""
CELLS: dict[str, dict[str, float]] = {
    "friction x0.7": {"sliding": 0.7, "torsional": 0.7},
    "friction x1.3": {"sliding": 1.3, "torsional": 1.5},
    "parts x1.4 mass": {"mass": 1.4},
    "parts x0.6 mass": {"mass": 0.6},
    "parts x1.3 wide": {"width": 1.3},
    "gains x0.75": {"arm_kp": 0.75, "gripper_kp": 0.75},
    "heavy on low friction": {"mass": 1.3, "sliding": 0.75},
    "friction x0.6": {"sliding": 0.6, "torsional": 0.6},
    "friction x1.5": {"sliding": 1.5, "torsional": 1.5},
    "parts x1.7 mass": {"mass": 1.7},
    "parts x0.5 mass": {"mass": 0.5},
    "parts x0.7 wide": {"width": 0.7},
    "finger gain x0.6": {"gripper_kp": 0.6},
    "finger gain x1.5": {"gripper_kp": 1.5},
    "arm gain x0.6": {"arm_kp": 0.6},
    "arm gain x1.5": {"arm_kp": 1.5},
    "light on high friction": {"mass": 0.7, "sliding": 1.4},
}
"""Factors on the nominal cell (training ranges: mass 0.4-1.6, width 0.8-1.9, sliding 0.8-1.2,
torsional 0.5-2, gains 0.8-1.2). The first seven are the benchmark's first version; the
other ten take each quantity further off in both directions, most beyond the training ranges (part
mass x0.5 and the torsional factors of x0.6 and x1.5 are inside them)."""


def load_factor(factors: dict[str, float]) -> float:
    """How much firmer a grip the cell needs than the nominal one: the slide-out force grows with the
    mass over the sliding friction, and the finger servo's force with its gain
    (:func:`pivotctl.scripted.loose_grip`). Above 1, a grip set for the nominal cell is too loose."""
    return factors.get("mass", 1.0) / (factors.get("sliding", 1.0) * factors.get("gripper_kp", 1.0))


COSTS = 0.10
"""A cell, on one simulator, is one where believing the nominal cell costs the scripted controller when
it succeeds there at least this much less often than the oracle (an absolute fraction: 0.10 is 10 pp).
There the model is wrong in a way that matters. In the others (a grip set too firm, an arm gain or a
width it does not use) its push and its margin absorb the error, and a lead there would say more about
which cells were drawn than about the policy."""
BACKEND_NAMES = {"mujoco": "MuJoCo", "pybullet": "PyBullet"}
"""How the plot names each backend."""
DODGE = 1.0
"""Offset between the controllers' series along the target axis in the plot, deg."""


def scene_toml(factors: dict[str, float]) -> str:
    """A scene file with the factors applied to the nominal cell."""
    lines = ["[contact]", f"sliding = {0.85 * factors.get('sliding', 1.0):.6g}",
             f"torsional = {0.004 * factors.get('torsional', 1.0):.6g}",
             "[arm]", f"kp = {30.0 * factors.get('arm_kp', 1.0):.6g}",
             "[gripper]", f"kp = {60000.0 * factors.get('gripper_kp', 1.0):.6g}"]
    for name, mass in NOMINAL.items():
        length, width = SIZES[name]
        lines += [f"[parts.{name}]", f"length = {length:.6g}", f"width = {width * factors.get('width', 1.0):.6g}",
                  "thickness = 0.004", f"mass = {mass * factors.get('mass', 1.0):.6g}"]
    return "\n".join(lines) + "\n"


def plot(reports: dict[str, dict[str, dict]], out: Path, runs: int, columns: int = 4) -> Path:
    """Fig. 4 for the mismatched cells from the sweeps' reports (``reports[cell][controller]``): a panel
    per cell and simulator, a series per controller pooled over the parts; writes ``out``."""
    panels: dict[str, dict[str, list[dict]]] = {}
    for name, by_controller in reports.items():
        for i, (label, report) in enumerate(by_controller.items()):
            offset = DODGE * (i - (len(by_controller) - 1) / 2)
            for cell in pooled_over_parts(report["cells"]):
                backend = cell["backend"]
                series = panels.setdefault(f"{name}: {BACKEND_NAMES.get(backend, backend)}", {})
                series.setdefault(label, []).append(
                    dict(cell, target=cell["target"] + offset))
    title = (f"Model mismatch through ruckig: final error against target, mean and std over {runs} run(s) x parts 1-3 "
             f"per target\n(controllers offset by {DODGE:g} deg along the target axis, so their error bars stay apart)")
    return error_grid(panels, out, title, columns)  # each series' legend gives its runs per cell and success


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="examples/policy-deploy")
    parser.add_argument("--runs", type=int, default=3, help="runs per cell")
    parser.add_argument("--cells", default="all", help="comma-separated names of CELLS, or all")
    parser.add_argument("--plot", type=Path, default=None,
                        help="PNG file for the Fig. 4-style plot (default: model_mismatch.png in the results folder)")
    args = parser.parse_args()
    chosen = list(CELLS) if args.cells == "all" else args.cells.split(",")
    unknown = [name for name in chosen if name not in CELLS]
    if unknown:
        parser.error(f"unknown cells {unknown}; choose from {list(CELLS)}")
    if args.plot is not None and args.plot.suffix.lower() != ".png":
        parser.error(f"--plot must name a .png file, got {args.plot}")
    work = Path(tempfile.mkdtemp(prefix="mismatch-"))
    nominal = work / "nominal.toml"
    nominal.write_text("# the default cell\n")
    print(f"machine: {platform.machine()} python {platform.python_version()}; policy {args.policy}; parts 1-3, "
          f"targets {TARGETS}, {args.runs} runs per cell, ruckig smoothing, both simulators")
    controllers = {
        "learned (told nominal)": [args.policy, "--controller-scene", str(nominal)],
        "scripted believing nominal": ["--controller", "scripted", "--controller-scene", str(nominal)],
        "scripted oracle": ["--controller", "scripted"],
    }
    table = ["| cell | load | " + " | ".join(f"{c} MuJoCo | {c} PyBullet" for c in controllers) + " |",
             "| --- | --- |" + " --- | --- |" * len(controllers)]
    totals: dict[str, dict[str, list[float]]] = {c: {"mujoco": [], "pybullet": []} for c in controllers}
    reports: dict[str, dict[str, dict]] = {}
    for name in chosen:
        scene = work / f"{name.replace(' ', '_')}.toml"
        scene.write_text(scene_toml(CELLS[name]))
        row = []
        for label, source in controllers.items():
            start = time.perf_counter()
            report = evaluate([*source, "--scene", str(scene)], "1,2,3", args.runs,
                              work / f"{scene.stem}-{label.split()[0]}{len(row)}",
                              options=["--targets", TARGETS, "--smoothing", "ruckig", "--ignore-contract"])
            reports.setdefault(name, {})[label] = report
            per_backend = report["summary"]["per_backend"]
            for backend, rate in per_backend.items():
                totals[label][backend].append(rate)
            print(f"{name}: {label}: " + ", ".join(f"{b} {v:.1%}" for b, v in per_backend.items())
                  + "; per part " + ", ".join(f"{p} {v:.0%}" for p, v in report["summary"]["per_part"].items())
                  + f" ({time.perf_counter() - start:.0f} s)")
            row += [f"{per_backend['mujoco']:.1%}", f"{per_backend['pybullet']:.1%}"]
        table.append(f"| {name} | {load_factor(CELLS[name]):.2f} | " + " | ".join(row) + " |")
    print("overall (mean over cells):")
    for label, by_backend in totals.items():
        print(f"  {label}: " + ", ".join(f"{b} {sum(v) / len(v):.1%}" for b, v in by_backend.items()))
    learned, believing, oracle = (totals[label] for label in
                                  ("learned (told nominal)", "scripted believing nominal", "scripted oracle"))
    subsets = [("all cells", lambda f: True), ("the cells where the nominal grip is too loose", lambda f: load_factor(f) > 1),
               ("the others", lambda f: load_factor(f) <= 1)]
    for title, keep in subsets:
        picked = [i for i, name in enumerate(chosen) if keep(CELLS[name])]
        if picked:
            print(f"learned lead over scripted believing nominal, {title} ({len(picked)}): " + ", ".join(
                f"{b} {100 * sum(learned[b][i] - believing[b][i] for i in picked) / len(picked):+.1f} pp" for b in learned))
    for backend in learned:
        leads = {chosen[i]: 100 * (learned[backend][i] - believing[backend][i]) for i in range(len(chosen))
                 if oracle[backend][i] - believing[backend][i] >= COSTS - 1e-9}  # float rates: 1.0 - 0.9 < 0.1
        if leads:
            worst = min(leads, key=leads.__getitem__)
            print(f"learned lead over scripted believing nominal where that belief costs it at least {100 * COSTS:.0f} pp "
                  f"against the oracle, {backend} ({len(leads)} cells: {', '.join(leads)}): "
                  f"{sum(leads.values()) / len(leads):+.1f} pp, the smallest {leads[worst]:+.1f} pp ({worst})")
    print("\n".join(table))
    print(f"results in {work}")
    out = args.plot or work / "model_mismatch.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    print(f"plot in {plot(reports, out, args.runs)}")


if __name__ == "__main__":
    sys.exit(main())
