"""Simulator backends behind one interface, chosen by name.

    >>> from pivotctl import backends
    >>> sim = backends.make("mujoco", scene, part="1")

Only this package imports a simulator; each backend module is imported when first asked for, so
a missing simulator affects only its own backend.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import sys
from collections.abc import Iterator
from types import ModuleType

from pivotctl.backends.base import ACTUATORS, Actuator, Backend, State
from pivotctl.errors import InputError

_REGISTRY: dict[str, str] = {
    "mujoco": "pivotctl.backends.mujoco:MujocoBackend",
    "pybullet": "pivotctl.backends.pybullet:PybulletBackend",
}


class UnknownBackendError(InputError):
    """A backend name that is not registered."""


@contextlib.contextmanager
def _descriptors_to_null(fds: tuple[int, ...] = (1, 2)) -> Iterator[None]:
    """Send the file descriptors ``fds`` (stdout and stderr) to /dev/null, and back to where they were after.

    Python's streams are flushed first, so that nothing they hold is lost; a descriptor that is not
    open (a daemon's) is left alone.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    saved: dict[int, int] = {}
    try:
        with open(os.devnull, "wb") as null:
            for fd in fds:
                with contextlib.suppress(OSError):
                    saved[fd] = os.dup(fd)
                    os.dup2(null.fileno(), fd)
            yield
    finally:
        for fd, copy in saved.items():
            os.dup2(copy, fd)
            os.close(copy)


def quiet_import(name: str) -> ModuleType:
    """The module ``name``, imported with stdout and stderr silenced at the file descriptor: PyBullet
    prints its "pybullet build time" banner from C as it loads, past ``sys.stdout`` and ``sys.stderr``,
    in every process that imports it (each eval worker)."""
    with _descriptors_to_null():
        return importlib.import_module(name)


def names() -> list[str]:
    """The registered backend names."""
    return sorted(_REGISTRY)


def register(name: str, entry_point: str) -> None:
    """Register a backend class under ``name`` as ``"module:Class"``."""
    _REGISTRY[name] = entry_point


def get(name: str) -> type[Backend]:
    """The backend class registered under ``name``."""
    if name not in _REGISTRY:
        raise UnknownBackendError(f"unknown backend {name!r}; choose from {', '.join(names())}")
    module, cls = _REGISTRY[name].split(":")
    return getattr(importlib.import_module(module), cls)


def make(name: str, scene, part: str = "1", actuator: Actuator = "position") -> Backend:
    """Build the backend ``name`` for ``scene`` with the catalog part ``part``."""
    return get(name)(scene, part=part, actuator=actuator)


__all__ = ["ACTUATORS", "Actuator", "Backend", "State", "UnknownBackendError", "get", "make", "names", "quiet_import",
           "register"]
