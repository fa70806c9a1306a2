"""Whether PPO keeps what it learns: each seed's last periodic evaluation against its best, and why it drifts.

Runs ``pivotctl train --preset P --seed S --out DIR/seedS --json`` per seed (position control, part 1,
the preset's evaluation), then prints each periodic evaluation; from ``episodes.csv`` per 100 000-step
window the share of training episodes that succeed, drop (ended early without success) and time out
(reached the task's max_steps), and the mean return of drops and of successes; from TensorBoard
(``tb/``) the policy's std, value loss, explained variance and approx KL at the start, middle and end;
and the reward scale: VecNormalize's return std (``vecnormalize.json`` and the checkpoints') and what
a drop, a step and the success bonus become once divided by it.

Goal (issue 13): the default preset, three seeds at 600 000 steps: every seed's last evaluation within
5 pp of its best.

    python benchmarks/drift.py [--preset default] [--seeds 0,1,2] [--steps 600000] [--out DIR] [--json]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import platform
import subprocess
import tempfile
import time
from pathlib import Path
from statistics import fmean
from typing import Any

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from pivotctl import presets, rules, runs

GOAL_PP = 5.0
WINDOW = 100_000
TAGS = ("train/std", "train/value_loss", "train/explained_variance", "train/approx_kl")


def read_csv(path: Path) -> list[dict[str, float]]:
    """The rows of a run's CSV log, as numbers."""
    with path.open() as f:
        return [{key: float(value) for key, value in row.items()} for row in csv.DictReader(f)]


def mean(values: list[float]) -> float | None:
    return fmean(values) if values else None


def windows(episodes: list[dict[str, float]], max_steps: int) -> list[dict[str, Any]]:
    """Per WINDOW env steps: episodes, shares that succeed / drop / time out, mean return of drops and successes."""
    grouped: dict[int, list[dict[str, float]]] = {}
    for e in episodes:
        grouped.setdefault(max(int(e["step"]) - 1, 0) // WINDOW * WINDOW, []).append(e)
    out, last = [], int(max(e["step"] for e in episodes))
    for start, rows in sorted(grouped.items()):
        wins = [e for e in rows if e["success"]]
        drops = [e for e in rows if not e["success"] and e["length"] < max_steps]
        timeouts = [e for e in rows if not e["success"] and e["length"] >= max_steps]
        end = min(start + WINDOW, last)
        out.append({"window": f"{start // 1000}-{end // 1000 if end % 1000 == 0 else end / 1000:g}k", "episodes": len(rows),
                    "success": len(wins) / len(rows), "drop": len(drops) / len(rows),
                    "timeout": len(timeouts) / len(rows), "drop_return": mean([e["return"] for e in drops]),
                    "success_return": mean([e["return"] for e in wins])})
    return out


def tensorboard(run_dir: Path) -> dict[str, list[float]]:
    """Start, middle and end value of each of TAGS in the run's TensorBoard logs."""
    series: dict[str, list[tuple[int, float]]] = {tag: [] for tag in TAGS}
    for log in sorted(p for p in (run_dir / runs.TENSORBOARD).iterdir() if p.is_dir()):
        acc = EventAccumulator(str(log))
        acc.Reload()
        for tag in TAGS:
            if tag in acc.Tags()["scalars"]:
                series[tag] += [(e.step, e.value) for e in acc.Scalars(tag)]
    picked = {}
    for tag, points in series.items():
        values = [v for _, v in sorted(points)]
        picked[tag] = [values[0], values[len(values) // 2], values[-1]] if values else []
    return picked


def reward_scale(run_dir: Path, episodes: list[dict[str, float]], max_steps: int) -> dict[str, Any]:
    """VecNormalize's return std (end, and at each checkpoint), and typical rewards divided by it."""
    stats = json.loads((run_dir / runs.VECNORMALIZE).read_text())
    std = math.sqrt(stats["ret_var"] + stats["epsilon"])
    at = {int(p.name.split("_")[2]): math.sqrt(json.loads(p.read_text())["ret_var"])
          for p in (run_dir / runs.CHECKPOINTS).glob("pivot_vecnormalize_*_steps.json")}
    drops = [e["return"] for e in episodes if not e["success"] and e["length"] < max_steps]
    steps = [(e["return"] - rules.SUCCESS_REWARD) / e["length"] for e in episodes if e["success"]]
    raw = {"drop": mean(drops), "step": mean(steps), "success": rules.SUCCESS_REWARD}
    return {"return_std": std, "clip": stats["clip_reward"], "std_at": dict(sorted(at.items())), "raw": raw,
            "normalized": {k: None if v is None else v / std for k, v in raw.items()},
            "drops_clipped": mean([float(d / std < -stats["clip_reward"]) for d in drops])}


def fmt(value: float | None, spec: str = ".2f") -> str:
    return "-" if value is None else format(value, spec)


def run_seed(preset: str, seed: int, steps: int | None, out: Path) -> dict[str, Any]:
    """Train one seed and gather its figures."""
    run_dir = out / f"seed{seed}"
    command = ["pivotctl", "train", "--preset", preset, "--seed", str(seed), "--out", str(run_dir), "--json"]
    if steps is not None:
        command += ["--steps", str(steps)]
    start = time.perf_counter()
    report = json.loads(subprocess.run(command, check=True, capture_output=True, text=True).stdout)
    wall = time.perf_counter() - start
    max_steps = int(runs.read_run_file(run_dir)["env"]["scene"]["task"]["max_steps"])
    evals = read_csv(run_dir / runs.EVALUATIONS)
    episodes = read_csv(run_dir / runs.EPISODES)
    best, last = max(e["success_rate"] for e in evals), evals[-1]["success_rate"]
    return {"seed": seed, "run_dir": str(run_dir), "steps_done": report["steps_done"], "wall_time": wall,
            "train_wall_time": report["wall_time"], "max_steps": max_steps, "best": best, "last": last,
            "gap_pp": 100 * (best - last), "evaluations": [{k: e[k] for k in ("step", "episodes", "success_rate",
                                                                              "drop_rate", "mean_abs_error")}
                                                             for e in evals],
            "windows": windows(episodes, max_steps), "tensorboard": tensorboard(run_dir),
            "reward_scale": reward_scale(run_dir, episodes, max_steps)}


def show(r: dict[str, Any]) -> None:
    """Print one seed's figures."""
    print(f"\n## seed {r['seed']}: {r['steps_done']:,} steps in {r['wall_time']:.0f} s "
          f"(training {r['train_wall_time']:.0f} s) -> {r['run_dir']}")
    print("evaluations (step: success / drops, mean |error|): " + "; ".join(
        f"{int(e['step']):,}: {e['success_rate']:.0%} / {e['drop_rate']:.0%}, {e['mean_abs_error']:.2f} deg"
        for e in r["evaluations"]))
    print(f"best {r['best']:.1%}, last {r['last']:.1%}: gap {r['gap_pp']:.1f} pp "
          f"({int(r['evaluations'][0]['episodes'])} episodes per evaluation)")
    print("\n| window | episodes | success | drop | timeout | mean return, drops | mean return, successes |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for w in r["windows"]:
        print(f"| {w['window']} | {w['episodes']} | {w['success']:.1%} | {w['drop']:.1%} | {w['timeout']:.1%} | "
              f"{fmt(w['drop_return'], '.1f')} | {fmt(w['success_return'], '.2f')} |")
    print("\n| TensorBoard | start | middle | end |\n| --- | --- | --- | --- |")
    for tag, values in r["tensorboard"].items():
        print(f"| {tag} | " + " | ".join(f"{v:.4g}" for v in values) + " |" if values else f"| {tag} | - | - | - |")
    s = r["reward_scale"]
    print(f"\nreward scale: return std {s['return_std']:.1f} at the end (" + ", ".join(
        f"{k:,}: {v:.1f}" for k, v in s["std_at"].items()) + f" at the checkpoints); rewards clipped at "
        f"+-{s['clip']:g} after normalization")
    for name in ("drop", "step", "success"):
        print(f"  {name}: raw {fmt(s['raw'][name], '.3f')} -> normalized {fmt(s['normalized'][name], '.4f')}")
    print(f"  drops whose normalized return passes the clip: {fmt(s['drops_clipped'], '.1%')}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="default", choices=list(presets.PRESETS))
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated seeds")
    parser.add_argument("--steps", type=int, default=None, help="env steps per seed (the preset's by default)")
    parser.add_argument("--out", type=Path, default=None, help="keep the runs here (a temporary folder otherwise)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    config = presets.preset(args.preset, total_steps=args.steps)
    machine = (f"{platform.machine()} {platform.processor() or ''} python {platform.python_version()}; preset "
               f"{args.preset}, seeds {','.join(map(str, seeds))}, {config.total_steps:,} steps, eval every "
               f"{config.eval_every:,} ({config.eval_runs} runs x {len(presets.EVAL_TARGETS)} targets)")
    out = args.out or Path(tempfile.mkdtemp(prefix="pivotctl-drift-"))
    if not args.json:
        print(f"machine: {machine}\nruns in {out}")
    results = []
    for seed in seeds:
        results.append(run_seed(args.preset, seed, args.steps, out))
        if not args.json:
            show(results[-1])
    met = all(r["gap_pp"] <= GOAL_PP for r in results)
    if args.json:
        print(json.dumps({"machine": machine, "out": str(out), "seeds": results, "goal_pp": GOAL_PP, "met": met}))
        return
    print("\n## summary\n\n| seed | best | last | gap (pp) | wall time (s) |\n| --- | --- | --- | --- | --- |")
    for r in results:
        print(f"| {r['seed']} | {r['best']:.1%} | {r['last']:.1%} | {r['gap_pp']:.1f} | {r['wall_time']:.0f} |")
    print(f"\nGoal: every seed's last evaluation within {GOAL_PP:g} pp of its best: {'met' if met else 'not met'}.")


if __name__ == "__main__":
    main()
