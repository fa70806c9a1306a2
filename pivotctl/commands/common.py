"""What the commands share: the one-line refusal, the options several take, and the checks of their values.

Only the standard library, typer, rich and pivotctl's light modules are imported here, so that every
command's ``--help`` (and a refusal of bad options) comes without torch, the simulators or rerun.
"""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn

import typer
from rich.console import Console
from rich.progress import Progress

from pivotctl import caps
from pivotctl.errors import InputError

if TYPE_CHECKING:
    from pivotctl.scene import Scene

console = Console()
RESULTS = "results.json"
"""The report in a folder that ``pivotctl eval --out`` wrote (``pivotctl plot`` reads it)."""

JsonOption = Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")]
SceneOption = Annotated[Path | None, typer.Option("--scene", help="TOML file overriding the default cell.")]
RobotOption = Annotated[Path | None, typer.Option("--robot", help="TOML robot limits (default: the built-in wrist "
                                                                   "and gripper at 500 Hz; see "
                                                                   "docs/concepts/deploying-safely.md).")]
SmoothingOption = Annotated[str, typer.Option(help="Setpoint shaping: none (each action at once, as in the paper) "
                                                  "or ruckig (as on the robot).")]
BelievedOption = Annotated[Path | None, typer.Option("--controller-scene", help="TOML file: the cell the controller "
                                                    "believes, where the evaluated one differs (the scripted controller "
                                                    "tunes its grip for it; a learned policy is told its part). "
                                                    "Default: the evaluated cell, an oracle.")]
RecordOption = Annotated[Path | None, typer.Option("--record", help="Write the rollout to this Rerun .rrd file "
                                                                     "(open it with: rerun FILE.rrd).")]


def say(text: str) -> None:
    """One line on stdout as written: never wrapped (paths stay whole for copying), no markup."""
    console.print(text, soft_wrap=True, markup=False, highlight=False)


def percent(value: float | None) -> str:
    """A rate for a table: whole percent, or "-" where there is none."""
    return "-" if value is None else f"{value:.0%}"


def fail(message: str) -> NoReturn:
    """Report bad input in one line (a message's line breaks folded) and exit with code 2."""
    typer.echo(f"pivotctl: error: {' '.join(message.split())}", err=True)
    raise typer.Exit(2)


@contextlib.contextmanager
def bad_input() -> Iterator[None]:
    """Turn the errors that mean "bad input" (:class:`pivotctl.errors.InputError`) into one line and exit code 2."""
    try:
        yield
    except InputError as exc:
        fail(str(exc))


@contextlib.contextmanager
def progress_bar(*columns: Any, disable: bool = False) -> Iterator[Progress]:
    """A rich progress bar on stderr that is taken down if the work under it fails, so that the error
    line after it (a refusal, a fault, an interruption) is the only line it leaves. On a stderr that is
    no terminal (a log, a pipe) it shows nothing: rich would print the finished bar there at the end, a
    line before whatever error comes after the work (a results file that cannot be written)."""
    stderr = Console(stderr=True)
    progress = Progress(*columns, console=stderr, disable=disable or not stderr.is_terminal)
    progress.start()
    try:
        yield progress
    except BaseException:
        if not disable:  # the display alone stopped: Progress.stop would end a log's bar with a blank line
            progress.live.transient = True  # erased from a terminal, never printed to a log or pipe
            progress.live.stop()
        raise
    progress.stop()


def check_choice(kind: str, value: str, choices: tuple[str, ...] | list[str]) -> str:
    """``value``, or a refusal naming the ``choices``."""
    if value not in choices:
        fail(f"unknown {kind} {value!r}; choose from {', '.join(choices)}")
    return value


def check_range(name: str, value: float | None, low: float, high: float) -> None:
    """Refuse option ``name`` unless ``low <= value <= high`` (NaN too; None is an option not given)."""
    if value is not None and not low <= value <= high:
        def show(bound: float) -> str:
            return f"{bound:,}" if isinstance(bound, int) else f"{bound:g}"

        fail(f"{name} must be between {show(low)} and {show(high)}, got {value}")


def check_seed(seed: int) -> None:
    """One seed range for every command (see :data:`pivotctl.caps.SEED_MAX`)."""
    check_range("--seed", seed, 0, caps.SEED_MAX)


def check_named(option: str, name: str | None) -> None:
    """Refuse an empty name for ``option`` (None: not given, the default applies)."""
    if name is not None and not name.strip():
        fail(f"{option} is empty; name one")


def check_backend(name: str, kind: str = "backend") -> str:
    """A simulator backend's name, or a refusal (of the option ``kind``) naming those there are."""
    from pivotctl import backends

    return check_choice(kind, name, backends.names())


def check_creatable(option: str, path: Path, folder: bool, parents: bool = True) -> None:
    """Refuse ``path`` unless a folder (``folder``) or a file can be written there, before any work starts.

    The check makes what is missing (the parent folders too, if ``parents``) and a probe file, then
    removes all of it, so that a refused command leaves nothing behind.
    """
    missing = list(itertools.takewhile(lambda p: not p.exists(), [path, *path.parents]))
    if not parents and len(missing) > 1:
        fail(f"cannot write {option} {path}: the folder {path.parent} does not exist")
    made: list[Path] = []
    try:
        for d in reversed(missing if folder else missing[1:]):
            d.mkdir()
            made.append(d)
        if path.exists() and path.is_dir() != folder:
            fail(f"{option} {path} is {'not a folder' if folder else 'a folder'}")
        if path.exists() and not folder and not path.is_file():
            fail(f"{option} {path} is not a regular file")
        probe = path / ".pivotctl-write-test" if folder else path
        if probe.exists():
            probe.open("ab").close()
        else:
            probe.touch(exist_ok=False)
            probe.unlink()
    except OSError as exc:
        fail(f"cannot write {option} {path}: {exc.strerror or exc}")
    finally:
        for d in reversed(made):
            with contextlib.suppress(OSError):
                d.rmdir()


def check_rrd(path: Path | None) -> None:
    """``--record``'s file: a .rrd that can be written (checked before the rollout starts)."""
    if path is None:
        return
    if path.suffix != ".rrd":
        fail(f"--record must name a .rrd file, got {path}")
    check_creatable("--record", path, folder=False)


def believed_scene(path: Path | None, parts: list[str]) -> Scene | None:
    """``--controller-scene``: the cell the controller believes, holding each of ``parts``; None: the evaluated one."""
    from pivotctl.scene import load_scene

    if path is None:
        return None
    believed = load_scene(path)
    for name in parts:
        if name not in believed.parts:
            fail(f"--controller-scene {path} has no part {name!r} (it has {', '.join(sorted(believed.parts))})")
    return believed


def believed_name(path: Path | None) -> str:
    """How a report names the cell the controller believed."""
    return "oracle (the evaluated cell)" if path is None else str(path)


def split(text: str | None) -> tuple[str, ...] | None:
    """A comma-separated option as a tuple of its items (None if not given)."""
    return None if text is None else tuple(item.strip() for item in text.split(",") if item.strip())


def warn_contract(differences: list[str]) -> None:
    """Say, one line each, how the setup differs from a policy's contract that ``--ignore-contract`` let through."""
    for difference in differences:
        typer.echo(f"pivotctl: warning: contract differs, going on as asked: {difference}", err=True)
