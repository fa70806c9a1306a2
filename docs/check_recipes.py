"""Every recipe the docs give, run as written, its stated outcome and time checked.

A recipe is a block of commands (a ``bash``, ``sh`` or ``shell`` fence) of README.md or docs/ with a comment on
the line before its fence::

    <!-- recipe: seconds=90 outcome="best evaluation: (9[5-9]|100)" -->

Every key is optional: ``seconds`` is the time the page states for the block, ``outcome`` a regular
expression that the block's output (stdout and stderr, in the order printed) must match, ``exit`` its exit
status (0 if not given), and ``quick`` marks a recipe that runs alone in seconds. ``speed`` is the machine's
speed when ``seconds`` was measured, as :func:`machine_speed` gives it (the env's steps per second): a shared
machine runs at half or a third of its speed on some days, so a recipe that gives it is held to its time
scaled to the speed now (``seconds x speed / now``), measured just before and just after it runs (their mean;
the speed also drifts within minutes). The report gives each timed recipe's speed, to copy with its time. A
block that cannot run
here says why instead, ``unchecked="two terminals: getting-started.md runs it as one script"``, and the
check lists it with that reason; every ``bash`` block of the pages carries one comment or the other
(``tests/test_docs.py``), so that none goes unchecked unsaid. The block runs in
``bash -e -o pipefail`` in a scratch folder that holds a link to the repository's ``examples/``, as a reader
runs it from a clone; a page's recipes share one folder and run in page order, so a recipe may use what one
before it on the page made (an eval of the run a train made).

A recipe fails where it exits otherwise, its output does not match, or, where it states a time, its time is
off by more than half either way. The quick recipes also run in the test suite (``tests/test_docs.py``),
which checks their exit status and outcome but not their time: a time is a benchmark's figure, not a test's.

    python docs/check_recipes.py [--quick] [--page docs/getting-started.md] [--recipe PAGE:LINE] [--json] [--keep DIR]

Exit status 0 when every recipe checked holds, 1 when one does not.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]
TOLERANCE = 0.5
"""How far a recipe's time may be off the time its page states, as a share of it, either way."""
TIMEOUT_FACTOR, TIMEOUT_MIN_S = 3.0, 120.0
"""A recipe is stopped after this many times its stated time, and never sooner than this."""
_MARK = re.compile(r"^\s*<!--\s*recipe:(?P<keys>.*?)-->\s*$")


@dataclass(frozen=True)
class Recipe:
    """A block of commands (:data:`SHELLS`) with its stated outcome: the page, the line of its fence, its script and claims."""

    page: Path
    line: int
    script: str
    seconds: float | None = None
    outcome: str | None = None
    exit: int = 0
    quick: bool = False
    speed: float | None = None
    """The machine's speed (:func:`machine_speed`) when ``seconds`` was measured, or None if not recorded."""
    unchecked: str | None = None
    """Why the block is not run here (a real cell, a display, several machines), or None for one that runs."""

    @property
    def where(self) -> str:
        return f"{self.page.relative_to(REPO)}:{self.line}"

    @property
    def title(self) -> str:
        """The block's first command, for reports."""
        return next(line.strip() for line in self.script.splitlines() if line.strip())


@dataclass(frozen=True)
class Outcome:
    """What a recipe did when it ran, and which of its claims held."""

    where: str
    title: str
    status: int | None
    seconds: float
    stated_seconds: float | None
    expected_seconds: float | None
    """The stated time scaled to the speed now (where the recipe gives the speed of its measurement), else stated."""
    speed: float | None
    """The machine's speed while the recipe ran (the mean of before and after), where it was measured."""
    exit_held: bool
    outcome_held: bool
    time_held: bool
    matched: str | None
    tail: str

    @property
    def held(self) -> bool:
        return self.exit_held and self.outcome_held and self.time_held


def recipes(page: Path) -> Iterator[Recipe]:
    """The recipes of a page: each block of commands whose fence follows a ``<!-- recipe: ... -->`` line."""
    return recipes_in(page, page.read_text(encoding="utf-8"))


_FENCE = re.compile(r"^ {0,3}(?P<ticks>`{3,})(?P<info>[^`]*)$")
SHELLS = ("bash", "sh", "shell", "console")
"""The languages of a block of commands to run: each such block is a recipe or says why it is not run."""


def _outside_fences(lines: list[str]) -> Iterator[tuple[int, str, str | None]]:
    """Each line outside a fenced block with its index, and for an opening fence its language (else None),
    as CommonMark reads fences: a block closes on a bare fence at least as long as the one that opened it."""
    opened: str | None = None
    for number, line in enumerate(lines):
        fence = _FENCE.match(line)
        if opened is not None:
            if fence and fence["ticks"].startswith(opened) and not fence["info"].strip():
                opened = None
            continue
        if fence:
            opened = fence["ticks"]
            yield number, line, fence["info"].strip().split(" ")[0]
        else:
            yield number, line, None


def recipes_in(page: Path, text: str) -> Iterator[Recipe]:
    """The recipes of ``text``, the markdown of ``page``, those marked ``unchecked`` among them."""
    lines = text.split("\n")
    for number, line, _ in _outside_fences(lines):
        mark = _MARK.match(line)  # a comment shown inside a block is an example, not a mark
        if not mark:
            continue
        where = f"{page.relative_to(REPO)}:{number + 1}"
        fence = _FENCE.match(lines[number + 1]) if number + 1 < len(lines) else None
        if not fence or fence["info"].strip().split(" ")[0] not in SHELLS:
            raise ValueError(f"{where}: a recipe comment must stand just before the fence of a block of commands "
                             f"(```{', ```'.join(SHELLS)})")
        body = []
        for inner in lines[number + 2:]:
            closing = _FENCE.match(inner)
            if closing and closing["ticks"].startswith(fence["ticks"]) and not closing["info"].strip():
                break
            body.append(inner)
        if not any(inner.strip() for inner in body):
            raise ValueError(f"{page.relative_to(REPO)}:{number + 2}: a recipe's block is empty")
        keys = _keys(mark.group("keys"), where)
        if "unchecked" in keys and len(keys) > 1:
            raise ValueError(f"{where}: an unchecked block states no other claim")
        if "speed" in keys and "seconds" not in keys:
            raise ValueError(f"{where}: speed is that of a stated time; give seconds=N too")
        yield Recipe(page, number + 2, "\n".join(body), **keys)


def bash_blocks(text: str) -> list[int]:
    """The line number (from 1) of each fence of ``text`` that opens a block of commands (:data:`SHELLS`), whether
    a recipe comment marks it or not."""
    return [number + 1 for number, _, language in _outside_fences(text.split("\n")) if language in SHELLS]


def _keys(text: str, where: str) -> dict:
    """The claims of a recipe comment: ``seconds=N outcome="REGEX" exit=N quick``, or ``unchecked="WHY"``."""
    keys: dict = {}
    try:
        words = shlex.split(text)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc} in the recipe comment") from None
    for word in words:
        name, _, value = word.partition("=")
        if name in keys:
            raise ValueError(f"{where}: recipe key {name!r} given twice")
        if name == "quick" and not value:
            keys["quick"] = True
        elif name in ("seconds", "speed"):
            number = _number(value)
            if number is None or not 0 < number < math.inf:
                raise ValueError(f"{where}: {name} must be a positive number, got {value!r}")
            keys[name] = number
        elif name == "exit":
            if not value.isdigit() or int(value) > 255:
                raise ValueError(f"{where}: exit must be an exit status, 0 to 255, got {value!r}")
            keys["exit"] = int(value)
        elif name == "outcome":
            try:
                re.compile(value)
            except re.error as exc:
                raise ValueError(f"{where}: outcome is not a regular expression ({exc})") from None
            keys["outcome"] = value
        elif name == "unchecked" and value.strip():
            keys["unchecked"] = value.strip()
        else:
            raise ValueError(f"{where}: unknown recipe key {word!r}; known: seconds=N, speed=N, outcome=REGEX, exit=N, "
                             "quick, unchecked=WHY")
    return keys


def _number(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def every_recipe() -> list[Recipe]:
    """The recipes of README.md and of every page under docs/."""
    return [recipe for page in PAGES for recipe in recipes(page)]


def scratch(folder: Path) -> Path:
    """``folder`` made ready as a reader's working directory: the examples beside it, nothing else."""
    (folder / "examples").symlink_to(REPO / "examples")
    return folder


def expected_seconds(recipe: Recipe, speed: float | None) -> float | None:
    """The time ``recipe`` should take at the machine's ``speed`` now: its stated time, scaled where it records
    the speed it was measured at."""
    if recipe.seconds is None or recipe.speed is None or speed is None:
        return recipe.seconds
    return recipe.seconds * recipe.speed / speed


def run(recipe: Recipe, folder: Path, speed: Callable[[], float] | None = None) -> Outcome:
    """Run ``recipe``'s block in ``folder`` with this interpreter's ``pivotctl`` first on PATH. With ``speed``
    (:func:`machine_speed`), a timed recipe's speed is measured before and after it runs, and its time held to
    the stated one scaled to their mean where the recipe gives the speed of its own measurement."""
    env = os.environ | {"PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    timed = speed is not None and recipe.seconds is not None
    before = _measured(speed) if timed else None
    limit = max(TIMEOUT_MIN_S, TIMEOUT_FACTOR * (expected_seconds(recipe, before) or 0))
    with tempfile.TemporaryFile() as printed:  # a file, not a pipe: a job left in the background cannot hold it
        start = time.perf_counter()
        block = subprocess.Popen(["bash", "-e", "-o", "pipefail", "-c", recipe.script], cwd=folder, env=env,
                                 stdout=printed, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            status: int | None = block.wait(timeout=limit)
        except subprocess.TimeoutExpired:
            status = None
        seconds = time.perf_counter() - start
        _end_group(block)  # whatever the block started and left running (an emulator, a training)
        printed.seek(0)
        output = printed.read().decode(errors="replace")
    if status is None:
        output += f"\n(stopped after {limit:.0f} s)"
    after = _measured(speed) if timed and before is not None else None
    now = None if before is None or after is None else (before + after) / 2
    expected = expected_seconds(recipe, now)
    found = re.search(recipe.outcome, output, flags=re.M) if recipe.outcome else None
    return Outcome(recipe.where, recipe.title, status, seconds, recipe.seconds, expected, now, status == recipe.exit,
                   recipe.outcome is None or found is not None,
                   expected is None or abs(seconds - expected) <= TOLERANCE * expected,
                   found.group(0) if found else None, output[-1500:])


def _end_group(block: subprocess.Popen) -> None:
    """Stop every process of ``block``'s session: SIGTERM, then SIGKILL to what is left after 5 s."""
    for sig, grace in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 0.0)):
        try:
            os.killpg(block.pid, sig)
        except ProcessLookupError:
            break
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline:
            try:
                os.killpg(block.pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)
    block.wait()


def _measured(speed: Callable[[], float] | None) -> float | None:
    """``speed()``, or None (said on stderr) where the probe fails: the recipe's time is then held unscaled."""
    if speed is None:
        return None
    try:
        return speed()
    except (OSError, ValueError, subprocess.SubprocessError) as exc:  # a probe that failed, hung or printed no figure
        print(f"the speed probe failed ({exc}); the time is held to the stated one, unscaled", file=sys.stderr)
        return None


def check(selected: list[Recipe], keep: Path | None = None, speed: Callable[[], float] | None = None) -> list[Outcome]:
    """Run the recipes, a page's in one scratch folder, in page order; with ``keep``, the folders are made
    there (one per page, named for it) and left, to look at what the recipes made."""
    outcomes = []
    for page in dict.fromkeys(recipe.page for recipe in selected):
        with contextlib.ExitStack() as stack:
            if keep is None:
                folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="recipes-")))
            else:
                folder = keep / str(page.relative_to(REPO).with_suffix("")).replace(os.sep, "-")
                folder.mkdir(parents=True)
            work = scratch(folder)
            for recipe in (r for r in selected if r.page == page):
                outcome = run(recipe, work, speed)
                outcomes.append(outcome)
                print(_line(outcome), file=sys.stderr, flush=True)
                if not outcome.held:  # what it printed last, to see why
                    print("    " + "\n    ".join(outcome.tail.splitlines()[-8:]), file=sys.stderr, flush=True)
    return outcomes


def _line(outcome: Outcome) -> str:
    stated = f" (stated {outcome.stated_seconds:.0f} s)" if outcome.stated_seconds is not None else ""
    if outcome.expected_seconds is not None and outcome.expected_seconds != outcome.stated_seconds:
        stated = f" (stated {outcome.stated_seconds:.0f} s, {outcome.expected_seconds:.0f} s at this speed)"
    if outcome.speed is not None:
        stated += f" at speed {outcome.speed:,.0f}"
    verdict = "holds" if outcome.held else "FAILS: " + ", ".join(
        what for what, held in (("exit", outcome.exit_held), ("outcome", outcome.outcome_held),
                                ("time", outcome.time_held)) if not held)
    matched = f"; shows {outcome.matched!r}" if outcome.matched else ""
    return (f"{outcome.where}: {outcome.title[:70]} -> exit {outcome.status}, {outcome.seconds:.1f} s{stated}{matched}: "
            f"{verdict}")


_SPEED_PROBE = f"""
import sys
sys.path.insert(0, {str(REPO / "benchmarks")!r})
import env_speed
from pivotctl.env import PivotEnv
env, actions = PivotEnv(), env_speed.actions(10_000)
print(len(actions) / min(env_speed.time_env(env, actions) for _ in range(3)))
"""


def machine_speed() -> float:
    """The default env's steps per second (best of 3 x 10 000 steps of ``benchmarks/env_speed.py``'s swing, in
    a fresh process): the machine's speed now, which on a shared machine varies from one day to the next as
    much as threefold. Training and evaluation, most of a recipe's time, step this env."""
    done = subprocess.run([sys.executable, "-c", _SPEED_PROBE], capture_output=True, text=True, timeout=120)
    if done.returncode != 0:
        raise ValueError(f"exit {done.returncode}: {(done.stderr.strip().splitlines() or [''])[-1]}")
    words = done.stdout.split()
    if not words:
        raise ValueError("it printed no figure")
    return float(words[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="only the quick recipes")
    parser.add_argument("--page", type=Path, action="append", help="only this page's recipes (repeat)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--keep", type=Path, help="run each page's recipes in a new folder under this one, and leave it")
    parser.add_argument("--recipe", action="append", metavar="PAGE:LINE",
                        help="only the recipe whose fence is at this line (as the report names it; repeat); it "
                             "runs alone, without the recipes before it on its page")
    args = parser.parse_args()
    for page in args.page or ():
        if page.resolve() not in PAGES:
            parser.error(f"--page {page} is not one of the pages (README.md and docs/**/*.md of {REPO})")
    on_pages = [r for r in every_recipe() if not args.page or r.page in {p.resolve() for p in args.page}]
    selected = [r for r in on_pages if r.unchecked is None and (r.quick or not args.quick)
                and (not args.recipe or r.where in args.recipe)]
    for where in args.recipe or ():
        marked = next((r for r in on_pages if r.where == where), None)
        if marked is None:
            parser.error(f"--recipe {where} is no recipe: give PAGE:LINE as the report names it")
        if marked.unchecked is not None:
            parser.error(f"--recipe {where} is not run here: {marked.unchecked}")
    unchecked = [r for r in on_pages if r.unchecked is not None and not args.recipe]
    if args.keep is not None and args.keep.exists():
        parser.error(f"--keep {args.keep} is there already; name a new folder")
    started = time.strftime("%Y-%m-%d %H:%M")
    speed = _measured(machine_speed) if any(r.seconds for r in selected) else None
    outcomes = check(selected, args.keep, machine_speed)
    if args.json:
        print(json.dumps({"date": started, "machine": f"{platform.machine()}, {os.cpu_count()} cores",
                          "speed_env_steps_per_s": None if speed is None else round(speed),
                          "recipes": [asdict(o) | {"held": o.held} for o in outcomes],
                          "unchecked": [{"where": r.where, "title": r.title, "why": r.unchecked} for r in unchecked]},
                         indent=1))
    else:
        at = "" if speed is None else f" (speed {speed:,.0f} env steps/s)"
        print(f"{started}, {platform.machine()} {os.cpu_count()} cores{at}: "
              f"{sum(o.held for o in outcomes)} of {len(outcomes)} recipes hold"
              + (f"; {len(unchecked)} not run here" if unchecked else ""))
        for outcome in outcomes:
            print(_line(outcome))
        for recipe in unchecked:
            print(f"{recipe.where}: {recipe.title[:70]} -> not run here: {recipe.unchecked}")
    return 0 if all(o.held for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
