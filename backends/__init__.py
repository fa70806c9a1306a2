"""Simulator backends behind one interface, chosen by name.

    >>> from pivotctl import backends
    >>> sim = backends.make("mujoco", scene, part="1")

Only this package imports a simulator; each backend module is imported when first asked for, so
a missing simulator affects only its own backend.
"""

from __future__ import annotations

import importlib

from pivotctl.backends.base import ACTUATORS, Actuator, Backend, State
from pivotctl.errors import InputError

_REGISTRY: dict[str, str] = {
    "mujoco": "pivotctl.backends.mujoco:MujocoBackend",
    "pybullet": "pivotctl.backends.pybullet:PybulletBackend",
}


class UnknownBackendError(InputError):
    """A backend name that is not registered."""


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


__all__ = ["ACTUATORS", "Actuator", "Backend", "State", "UnknownBackendError", "get", "make", "names", "register"]
