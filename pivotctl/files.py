"""Read a file pivotctl is given: a regular file only, and never more than a stated cap.

Every file a command reads (a scene or robot TOML file, a run file, a log, a policy) goes through
:func:`read_bytes` or :func:`open_regular`. A path can name anything: a FIFO, on which a plain
``open`` waits forever for a writer; ``/dev/zero`` or a symlink to it, which never ends; a file that
grows as it is read. So the file is opened with ``O_NONBLOCK`` (a FIFO's open returns at once), the
open descriptor is checked with ``fstat`` to be a regular file (so a path swapped after a check
cannot slip through), and at most ``cap + 1`` bytes are read. The caps, with their reasons, are in
:mod:`pivotctl.caps`. Each refusal is ``error`` (an :class:`pivotctl.errors.InputError`) naming
``what`` the file is.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any


def size_text(bytes_: int) -> str:
    """A cap for a message: in KiB or MiB."""
    return f"{bytes_ // 2**20} MiB" if bytes_ >= 2**20 else f"{bytes_ // 2**10} KiB"


@contextlib.contextmanager
def open_regular(path: Path, cap: int, what: str, error: type[ValueError]) -> Iterator[IO[bytes]]:
    """The regular file at ``path`` open for binary reading, if it holds at most ``cap`` bytes.

    For a reader that seeks (a zip): the size is the open file's own, from ``fstat``.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise error(f"{what} {path} does not exist") from None
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise error(f"{what} {path} is not a regular file")
        if info.st_size > cap:
            raise error(f"{what} {path} is larger than {size_text(cap)}")
    except BaseException:
        os.close(fd)
        raise
    with os.fdopen(fd, "rb") as file:
        yield file


def read_bytes(path: Path, cap: int, what: str, error: type[ValueError]) -> bytes:
    """The content of the regular file at ``path``, refused if it holds more than ``cap`` bytes."""
    try:
        with open_regular(path, cap, what, error) as file:
            content = file.read(cap + 1)  # a file grown since fstat is still read no further than this
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    if len(content) > cap:
        raise error(f"{what} {path} is larger than {size_text(cap)}")
    return content


def read_text(path: Path, cap: int, what: str, error: type[ValueError]) -> str:
    """:func:`read_bytes` decoded as UTF-8; a file holding a NUL byte is not text, and is refused."""
    content = read_bytes(path, cap, what, error)
    if b"\x00" in content:
        raise error(f"{what} {path} holds a NUL byte; not a text file")
    try:
        return content.decode()
    except UnicodeDecodeError as exc:
        raise error(f"{what} {path} is not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def read_json(path: Path, cap: int, what: str, error: type[ValueError]) -> Any:
    """The JSON value in the file at ``path`` (see :func:`read_text`)."""
    text = read_text(path, cap, what, error)
    try:
        return json.loads(text)
    except (ValueError, RecursionError) as exc:  # ValueError: also ints past Python's digit limit
        raise error(f"{path} is not a readable {what}: {exc}") from None


def csv_rows(path: Path, cap: int, what: str, error: type[ValueError]) -> Iterator[list[str]]:
    """The header of the CSV file at ``path``, then its rows, one at a time (a log of a million rows
    is never held as a million lists); blank lines are skipped.

    A field past :func:`csv.field_size_limit` (128 KiB), or a row of more or fewer fields than the
    header, is refused when it is reached.
    """
    reader = csv.reader(io.StringIO(read_text(path, cap, what, error), newline=""))
    try:
        header = next(reader, None)
        if not header:
            raise error(f"{what} {path} has no header line")
        yield header
        for row in reader:
            if row and len(row) != len(header):
                raise error(f"{what} {path}: line {reader.line_num} has {len(row)} fields, not the "
                            f"{len(header)} of its header")
            if row:
                yield row
    except csv.Error as exc:
        raise error(f"{path} is not a readable {what}: line {reader.line_num}: {exc}") from None


def read_csv(path: Path, cap: int, what: str, error: type[ValueError]) -> list[dict[str, str]]:
    """The rows of the CSV file at ``path`` as dicts keyed by its header (see :func:`csv_rows`)."""
    rows = csv_rows(path, cap, what, error)
    header = next(rows)
    return [dict(zip(header, row, strict=True)) for row in rows]
