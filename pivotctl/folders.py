"""Writing only what a command owns: files that appear whole or not at all, and folders swapped in whole.

A command replaces or deletes nothing it did not write. Its files are written beside their place and
renamed into it (:func:`atomic_write`), so a full disk or a kill leaves the old file or none, never
part of one; a folder it writes as a whole is made beside its place and swapped in
(:func:`swap_in`), so a failure leaves the old folder whole. Only the standard library is imported
here: recordings and the commands' checks use it without loading the simulators.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

TEMPORARY = ".tmp"
"""What :func:`atomic_write` puts before a file's suffix while writing it."""


def temporary(path: Path) -> Path:
    """Where :func:`atomic_write` writes ``path`` before renaming it into place: ``NAME.tmp.SUFFIX``, the
    suffix kept last so that writers that choose a format by it (a plot's PNG, a zip) write the same file."""
    return path.with_name(f"{path.stem}{TEMPORARY}{path.suffix}")


def atomic_write(path: Path, write: Callable[[Path], Any]) -> None:
    """Call ``write`` on a temporary path beside ``path``, then move the result into place.

    A reader sees the old file or the new one, never part of one; a failed ``write`` (a full disk
    among others) leaves nothing.
    """
    tmp = temporary(path)
    try:
        write(tmp)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_writes(writes: dict[Path, Callable[[Path], Any]]) -> None:
    """Write every file of ``writes`` as :func:`atomic_write` does, all before any is moved into place:
    one that cannot be written (a full disk) leaves every final name as it was."""
    done: list[Path] = []
    try:
        for path, write in writes.items():
            write(temporary(path))
            done.append(path)
        for path in done:
            temporary(path).replace(path)
    finally:
        for path in writes:
            temporary(path).unlink(missing_ok=True)


def swap_in(staging: Path, out: Path, old: Iterable[str] = ()) -> None:
    """Move the folder ``staging`` to ``out``; an ``out`` already there, holding only the files named
    ``old``, is moved aside first and removed once the new one is in place (put back if the move fails).

    ``staging`` and ``out`` are siblings, so each move is a rename: at every moment ``out`` is the
    old folder or the new one, and a failure leaves the old one whole.
    """
    if not out.exists():
        staging.replace(out)
        return
    aside = staging.with_name(staging.name + ".old")
    out.replace(aside)
    try:
        staging.replace(out)
    except BaseException:
        aside.replace(out)
        raise
    for name in old:
        (aside / name).unlink(missing_ok=True)
    with contextlib.suppress(OSError):  # something appeared in it meanwhile: kept, beside the new folder
        aside.rmdir()


def missing_folders(path: Path) -> list[Path]:
    """The folders that making ``path`` (with its parents) would create, innermost first."""
    found = []
    for folder in (path, *path.parents):
        if os.path.lexists(folder):
            break
        found.append(folder)
    return found


def remove_made(made: list[Path], files: Iterable[Path] = ()) -> None:
    """Undo what a command made: ``files`` it wrote, then the folders it created (``made``, innermost
    first), each only if it is empty by then: anything another put there is kept."""
    for file in files:
        file.unlink(missing_ok=True)
    for folder in made:
        with contextlib.suppress(OSError):
            folder.rmdir()
