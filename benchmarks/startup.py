"""Start-up time: ``pivotctl --help`` and each command's ``--help`` against ``python -c "import torch"``.

Each is run ``--repeats`` times as a fresh process, interleaved, and the median wall time is kept;
the ratio is pivotctl's median over torch's, measured in the same run. Goal (issue 14):
``pivotctl --help`` under a third of the time of importing torch.

    python benchmarks/startup.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import platform
import shutil
import statistics
import subprocess
import sys
import time

GOAL = 1 / 3


def seconds(argv: list[str]) -> float:
    """Wall time of one run of ``argv`` (its output discarded; it must succeed)."""
    start = time.perf_counter()
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    pivotctl = shutil.which("pivotctl") or sys.exit("pivotctl is not on PATH; install the project first")
    cases = {"python -c 'import torch'": [sys.executable, "-c", "import torch"], "pivotctl --help": [pivotctl, "--help"]}
    from pivotctl.cli import app  # typer and pivotctl's light modules: the commands it registers

    commands = [[c.name or c.callback.__name__] for c in app.registered_commands] + [
        [group.name, c.name or c.callback.__name__]
        for group in app.registered_groups for c in group.typer_instance.registered_commands]
    cases |= {f"pivotctl {' '.join(words)} --help": [pivotctl, *words, "--help"] for words in commands}
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(args.repeats):
        for name, argv in cases.items():
            times[name].append(seconds(argv))
    print(f"machine: {platform.machine()} python {platform.python_version()}; median of {args.repeats} fresh processes")
    medians = {name: statistics.median(t) for name, t in times.items()}
    torch = medians["python -c 'import torch'"]
    for name, median in medians.items():
        print(f"{name:32s} {median * 1000:7.0f} ms   {median / torch:5.2f} x import torch")
    ratio = medians["pivotctl --help"] / torch
    print(f"ratio pivotctl --help / import torch: {ratio:.2f} (goal below {GOAL:.2f}): {'met' if ratio < GOAL else 'not met'}")


if __name__ == "__main__":
    main()
