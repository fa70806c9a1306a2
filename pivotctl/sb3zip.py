"""Read a stable-baselines3 ``.zip`` as data: its plain JSON fields and its weights, never its pickles.

An SB3 zip holds ``data`` (JSON in which some values are base64 cloudpickle under ``":serialized:"``),
``policy.pth`` and ``policy.optimizer.pth`` (tensors) and a version file. ``PPO.load`` unpickles every
serialized field, so a crafted file runs code. Here the JSON is parsed with :mod:`json` and every
serialized value is dropped unread; the tensors go through ``torch.load(weights_only=True)``, which
only rebuilds tensors and plain containers. torch is imported only when weights are read.
"""

from __future__ import annotations

import io
import json
import os
import struct
import zipfile
from pathlib import Path
from typing import Any, BinaryIO

from pivotctl import caps, files

MAX_FILE_BYTES = MAX_MEMBER_BYTES = caps.POLICY_FILE_BYTES_MAX
MAX_DATA_BYTES = caps.POLICY_DATA_BYTES_MAX
DATA = "data"
POLICY_WEIGHTS = "policy.pth"
OPTIMIZER_STATE = "policy.optimizer.pth"


_END_RECORD = b"PK\x05\x06"
"""The signature of a zip's end of central directory record (PKWARE APPNOTE 4.3.16)."""
_END_RECORD_BYTES = 22
_COMMENT_BYTES_MAX = 0xFFFF
"""The record, and the comment that may follow it: the record lies in the last 22 + 65 535 bytes."""


class ZipError(ValueError):
    """A file that is not a readable stable-baselines3 zip."""


def _member(path: Path, name: str, cap: int = MAX_MEMBER_BYTES) -> bytes:
    """The bytes of member ``name`` of the zip at ``path`` (a regular file within the caps), at most ``cap`` of them."""
    try:
        with files.open_regular(path, MAX_FILE_BYTES, "policy file", ZipError) as file:
            _check_members(file, path)
            with zipfile.ZipFile(file) as archive:
                try:
                    info = archive.getinfo(name)
                except KeyError:
                    raise ZipError(f"{path} has no {name!r}; not a stable-baselines3 policy file") from None
                if info.file_size > cap:
                    raise ZipError(f"{path}: {name} unpacks to more than {files.size_text(cap)}")
                with archive.open(info) as member:
                    content = member.read(cap + 1)  # the size a zip declares is its writer's word
    except (OSError, zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError, EOFError, RuntimeError) as exc:
        raise ZipError(f"{path} is not a readable zip: {exc}") from None
    if len(content) > cap:
        raise ZipError(f"{path}: {name} unpacks to more than {files.size_text(cap)}")
    return content


def _check_members(file: BinaryIO, path: Path) -> None:
    """Refuse a zip whose end record lists more than :data:`pivotctl.caps.POLICY_ZIP_MEMBERS_MAX` members,
    before :mod:`zipfile` reads its whole central directory. Not a zip: left for zipfile to say so."""
    size = file.seek(0, os.SEEK_END)
    tail = min(size, _END_RECORD_BYTES + _COMMENT_BYTES_MAX)
    file.seek(size - tail)
    end = file.read(tail)
    at = end.rfind(_END_RECORD)
    if at >= 0 and len(end) - at >= _END_RECORD_BYTES:
        members = struct.unpack_from("<H", end, at + 10)[0]  # the central directory's total entries
        if members > caps.POLICY_ZIP_MEMBERS_MAX:
            raise ZipError(f"{path} lists {members:,} members; a policy file holds at most "
                           f"{caps.POLICY_ZIP_MEMBERS_MAX}")
    file.seek(0)


def read_data(path: str | Path) -> dict[str, Any]:
    """The ``data`` fields that are plain JSON (numbers, strings, lists); serialized ones are left out."""
    path = Path(path)
    try:
        data = json.loads(_member(path, DATA, MAX_DATA_BYTES))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ZipError(f"{path}: its data is not JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ZipError(f"{path}: its data is not a JSON object")
    return {key: value for key, value in data.items()
            if not (isinstance(value, dict) and ":serialized:" in value)}


def read_weights(path: str | Path, name: str = POLICY_WEIGHTS) -> dict[str, Any]:
    """A state dict from the zip, loaded with ``weights_only=True`` (tensors and containers only)."""
    import torch

    path = Path(path)
    content = _member(path, name)
    try:
        state = torch.load(io.BytesIO(content), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for a corrupt or refused file
        raise ZipError(f"{path}: {name} is not a plain tensor file ({type(exc).__name__}: {exc})"[:400]) from None
    if not isinstance(state, dict):
        raise ZipError(f"{path}: {name} does not hold a state dict")
    return state
