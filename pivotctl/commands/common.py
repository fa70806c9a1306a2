"""What the commands share: the one-line refusal, the options several take, and the checks of their values.

Only the standard library, typer and pivotctl's light modules are imported here, so that every
command's ``--help`` (and a refusal of bad options) comes without torch, the simulators or rerun; rich
loads when a command first prints through it.
"""

from __future__ import annotations

import contextlib
import itertools
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn

import typer

from pivotctl import caps
from pivotctl.errors import InputError
from pivotctl.lists import comma_items, refuse_repeats
from pivotctl.specs import actuators, backend_names, observation_modes

if TYPE_CHECKING:
    from rich.console import Console
    from rich.progress import Progress

    from pivotctl.scene import Scene

RESULTS = "results.json"
"""The report in a folder that ``pivotctl eval --out`` wrote (``pivotctl plot`` reads it)."""
ERROR_FIGURE = "error_vs_target.png"
"""The figure ``pivotctl eval --out`` writes beside its results (``pivotctl plot`` never writes over it)."""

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


def _presets() -> tuple[str, ...]:
    """The training presets' names."""
    from pivotctl.presets import PRESETS

    return tuple(PRESETS)


CHOICES: dict[str, Callable[[], str]] = {
    "{backends}": lambda: ", ".join(backend_names()),
    "{actuators}": lambda: " or ".join(actuators()),
    "{observations}": lambda: ", ".join(observation_modes()),
    "{presets}": lambda: ", ".join(_presets()),
}
"""The choices an option's help names by these fields, filled in as the help is shown (:func:`with_choices`):
the modules they come from (the simulators' registry, the policy interface, the presets and the scene they
read) then load where a command needs them, not as the commands are built, which every command line does."""


def with_choices(text: str) -> str:
    """An option's help with the :data:`CHOICES` it names filled in."""
    for field, choices in CHOICES.items():
        if field in text:
            text = text.replace(field, choices())
    return text


def console() -> Console:
    """A rich console on stdout, for a table or a line: rich loads only for what prints through it, which
    no refusal and no help does."""
    from rich.console import Console

    return Console()


def say(text: str) -> None:
    """One line on stdout as written: never wrapped (paths stay whole for copying), no markup."""
    console().print(text, soft_wrap=True, markup=False, highlight=False)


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
    from rich.console import Console
    from rich.progress import Progress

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


def check_ray_address(address: str | None) -> None:
    """Refuse a ``--address`` that is empty, not HOST:PORT, or where no Ray head answers, at once: before a policy
    loads or anything is written (None: not given, a local Ray is started)."""
    if address is None:
        return
    if not address.strip():
        fail("--address is empty; give HOST:PORT")
    from pivotctl import cluster

    with bad_input():
        cluster.check_address(address)


def check_backend(name: str, kind: str = "backend") -> str:
    """A simulator backend's name, or a refusal (of the option ``kind``) naming those there are."""
    from pivotctl import backends

    return check_choice(kind, name, backends.names())


def check_backends(text: str, option: str = "--backend") -> list[str]:
    """The backends of an option that takes several: one name, several comma-separated, or ``all`` (every
    registered one); or a refusal that names each of these forms."""
    from pivotctl import backends

    known = backends.names()
    forms = f"choose from {', '.join(known)}, several comma-separated (as {','.join(known)}) or all"
    chosen = list(split(text, option) or ())
    if chosen == ["all"]:
        return known
    if not chosen:
        fail(f"{option} {text!r} names no backend; {forms}")
    if "all" in chosen:
        fail(f"{option} all takes every backend; give it alone, not in a list")
    for name in chosen:
        if name not in known:
            fail(f"unknown backend {name!r}; {forms}")
    return chosen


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
    """``--record``'s file: a new .rrd that can be written (checked before the rollout starts). One that is there
    is refused: a recording is not told from another's, and nothing is written over that pivotctl did not write."""
    if path is None:
        return
    if path.suffix != ".rrd":
        fail(f"--record must name a .rrd file, got {path}")
    check_creatable("--record", path, folder=False)
    if os.path.lexists(path):
        fail(f"--record {path} is there; nothing is written over: choose another file")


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


def split(text: str | None, option: str) -> tuple[str, ...] | None:
    """The comma-separated ``option`` as a tuple of its items (None if not given), by the rules of every list
    (:mod:`pivotctl.lists`: no empty item, none twice)."""
    if text is None:
        return None
    with bad_input():
        given = tuple(item for item in comma_items(text, option) if item)
        refuse_repeats(given, text, option)
    return given


def warn_contract(differences: list[str]) -> None:
    """Say, one line each, how the setup differs from a policy's contract that ``--ignore-contract`` let through."""
    for difference in differences:
        typer.echo(f"pivotctl: warning: contract differs, going on as asked: {difference}", err=True)
