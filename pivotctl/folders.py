"""Writing only what a command owns: files that appear whole or not at all, and folders swapped in whole.

A command replaces or deletes nothing it did not write. Its files are written beside their place and
renamed into it (:func:`atomic_write`), so a full disk or a kill leaves the old file or none, never
part of one; a folder it writes as a whole is made beside its place and swapped in
(:func:`swap_in`), so a failure leaves the old folder whole. Only the standard library is imported
here: recordings and the commands' checks use it without loading the simulators.
"""

from __future__ import annotations

import contextlib
import errno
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


def _unused_temporary(path: Path) -> Path:
    """:func:`temporary` of ``path``, or, where something is already there (a file of the user's own of that
    name), one with this process's id and a count added: a write never goes over what it did not make."""
    tmp, count = temporary(path), 0
    while os.path.lexists(tmp):
        count += 1
        tmp = path.with_name(f"{path.stem}{TEMPORARY}.{os.getpid()}.{count}{path.suffix}")
    return tmp


def with_temporaries(names: Iterable[str]) -> tuple[str, ...]:
    """``names`` and the names :func:`atomic_write` first writes them under: what a command that writes
    ``names`` may find of its own in a folder."""
    names = tuple(names)
    return names + tuple(temporary(Path(name)).name for name in names)


def atomic_write(path: Path, write: Callable[[Path], Any]) -> None:
    """Call ``write`` on a temporary path beside ``path``, then move the result into place.

    A reader sees the old file or the new one, never part of one; a failed ``write`` (a full disk
    among others) leaves nothing.
    """
    tmp = _unused_temporary(path)
    try:
        write(tmp)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_writes(writes: dict[Path, Callable[[Path], Any]]) -> None:
    """Write every file of ``writes`` as :func:`atomic_write` does, all before any is moved into place:
    one that cannot be written (a full disk) leaves every final name as it was."""
    temporaries = {path: _unused_temporary(path) for path in writes}
    done: list[Path] = []
    try:
        for path, write in writes.items():
            write(temporaries[path])
            done.append(path)
        for path in done:
            temporaries[path].replace(path)
    finally:
        for tmp in temporaries.values():
            tmp.unlink(missing_ok=True)


class Changed(Exception):
    """What :func:`swap_in` found at its place is not what it may replace; the place is as it found it."""


def swap_in(staging: Path, out: Path, replaceable: Callable[[Path], str | None] | None = None,
            old: Iterable[str] = ()) -> None:
    """Move the folder ``staging`` to ``out``, which must be free at that moment, or hold what may be replaced.

    Without ``replaceable``, ``out`` must not be there, or be an empty folder: one that holds anything
    when the move is made (written since the command checked it) is kept, and :class:`Changed` raised.
    The move is a rename, which the kernel refuses onto a folder that is not empty, so a folder that
    appears at ``out`` after that check is never written over either.

    With ``replaceable``, an ``out`` already there is moved aside first (renamed, so that nothing can be
    added to it at its place any more) and then checked as it is now: ``replaceable(aside)`` says why
    it may not be replaced, or None. If it may not (a file of the user's own added to it meanwhile),
    it is put back and :class:`Changed` raised; if it may, the new folder is moved in and the old one's
    files named ``old`` removed with it. Anything else found in the old folder by then (added in the
    instant between the check and the removal) is never removed: :class:`Changed` says where it is.

    ``staging`` and ``out`` are siblings, so each move is a rename: at every moment ``out`` is the old
    folder or the new one, and a failure leaves the old one whole.
    """
    if replaceable is None or not os.path.lexists(out):
        _move_to_free(staging, out)
        return
    aside = staging.with_name(staging.name + ".old")
    os.rename(out, aside)
    try:
        reason = replaceable(aside)
        if reason is not None:
            raise Changed(f"{out} {reason}")
        _move_to_free(staging, out)
    except BaseException:
        try:
            os.rename(aside, out)
        except OSError:  # something was put at out meanwhile: both are kept, and the message says where
            raise Changed(f"{out} changed while it was being replaced: what was there is kept in {aside}, "
                          f"what is there now was not touched") from None
        raise
    for name in old:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(aside / name)
    try:
        os.rmdir(aside)
    except OSError:
        raise Changed(f"{out} was replaced, but files were added to the folder it replaced while it was "
                      f"being removed: they are kept in {aside}") from None


def _move_to_free(staging: Path, out: Path) -> None:
    """Rename ``staging`` to ``out``, which must not be there or be an empty folder; :class:`Changed` otherwise."""
    taken = f"{out} appeared while the new one was being written; it was not touched, nothing was moved there"
    try:
        os.rmdir(out)  # an empty folder only: the kernel refuses one that holds anything, which is kept
        emptied = True
    except FileNotFoundError:
        emptied = False
    except OSError:
        raise Changed(taken) from None
    try:
        os.rename(staging, out)  # refused onto a folder that is not empty, or onto a file
    except OSError as exc:
        if emptied:
            with contextlib.suppress(OSError):
                os.mkdir(out)
        if isinstance(exc, FileExistsError | IsADirectoryError | NotADirectoryError) or exc.errno == errno.ENOTEMPTY:
            raise Changed(taken) from None
        raise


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
