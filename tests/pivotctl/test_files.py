"""Reading a file pivotctl is given: regular files only, never past a cap, a FIFO never waited on."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from pivotctl import files
from pivotctl.errors import InputError

CAP = 1000


class Refused(InputError):
    """The error the tests ask the readers to raise."""


def test_a_regular_file_within_its_cap_is_read_whole(tmp_path: Path) -> None:
    path = tmp_path / "f"
    path.write_bytes(b"x" * CAP)
    assert files.read_bytes(path, CAP, "test file", Refused) == b"x" * CAP


def test_a_file_past_its_cap_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "f"
    path.write_bytes(b"x" * (CAP + 1))
    with pytest.raises(Refused, match="test file .* is larger than"):
        files.read_bytes(path, CAP, "test file", Refused)


@pytest.mark.parametrize("make", [
    pytest.param(os.mkfifo, id="a FIFO"),
    pytest.param(lambda path: path.symlink_to("/dev/zero"), id="a symlink to /dev/zero"),
    pytest.param(lambda path: path.mkdir(), id="a folder"),
])
def test_what_is_not_a_regular_file_is_refused_at_once(tmp_path: Path, make) -> None:
    path = tmp_path / "f"
    make(path)
    start = time.perf_counter()
    with pytest.raises(Refused, match="is not a regular file"):
        files.read_bytes(path, CAP, "test file", Refused)
    assert time.perf_counter() - start < 1  # a FIFO's open does not wait for a writer


def test_a_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(Refused, match="test file .*missing does not exist"):
        files.read_bytes(tmp_path / "missing", CAP, "test file", Refused)


@pytest.mark.parametrize(("content", "message"), [
    (b"a\x00b", "holds a NUL byte"), (b"\xff\xfe", "is not UTF-8 text"),
])
def test_text_is_utf8_without_nul_bytes(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "f"
    path.write_bytes(content)
    with pytest.raises(Refused, match=message):
        files.read_text(path, CAP, "test file", Refused)


@pytest.mark.parametrize("text", ["{", "[" * 100_000 + "]" * 100_000, "9" * 5000])
def test_json_that_does_not_parse_is_refused(tmp_path: Path, text: str) -> None:
    path = tmp_path / "f.json"
    path.write_text(text)
    with pytest.raises(Refused, match="is not a readable test file"):
        files.read_json(path, 10**6, "test file", Refused)


def test_csv_rows_come_as_dicts_of_the_header(tmp_path: Path) -> None:
    path = tmp_path / "log.csv"
    path.write_text("step,rate\n1,0.5\n\n2,1.0\n")
    assert files.read_csv(path, CAP, "log", Refused) == [{"step": "1", "rate": "0.5"}, {"step": "2", "rate": "1.0"}]


@pytest.mark.parametrize(("text", "message"), [
    ("", "has no header line"), ("step,rate\n1\n", "line 2 has 1 fields, not the 2"),
    ("step,rate\n1,2,3\n", "line 2 has 3 fields"), ("step,rate\n1," + "9" * 200_000 + "\n", "field larger than field limit"),
])
def test_csv_that_is_not_a_table_is_refused(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "log.csv"
    path.write_text(text)
    with pytest.raises(Refused, match=message):
        files.read_csv(path, 10**6, "log", Refused)
