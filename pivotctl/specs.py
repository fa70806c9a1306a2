"""The env a command runs in, resolved in one place, with each rule of an env checked once.

A command starts from a policy's env (:attr:`pivotctl.policy.LearnedPolicy.spec`) or, with no policy,
the default one, and changes what its options or a tune file's ``[env]`` table ask for
(:class:`Overrides`); :func:`resolve_spec` makes the change and checks the result with :func:`check_spec`,
the same rules a run file's env is read with (:func:`pivotctl.runs.env_spec`). No command builds an
:class:`~pivotctl.runs.EnvSpec` of its own.

Only light modules are imported here at first, so that the CLI can name the choices (:data:`SMOOTHINGS`,
:func:`observation_modes`) without loading the simulators.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pivotctl import caps
from pivotctl.errors import InputError

if TYPE_CHECKING:
    from pivotctl.runs import EnvSpec
    from pivotctl.scene import Scene

SMOOTHINGS = ("none", "ruckig")
"""Setpoint shaping: each action at once (as in the paper), or ruckig's (as on the robot)."""


class SpecError(InputError):
    """An env that cannot be set up as asked; the message names the value."""


def observation_modes() -> tuple[str, ...]:
    """The observation modes registered now (:mod:`pivotctl.interface`): the one place the CLI's choices and
    the checks take them from."""
    from pivotctl import interface

    return interface.mode_names()


def actuators() -> tuple[str, ...]:
    """How joint R may be driven."""
    from pivotctl.backends import ACTUATORS

    return tuple(ACTUATORS)


def backend_names() -> tuple[str, ...]:
    """The registered simulator backends."""
    from pivotctl import backends

    return tuple(backends.names())


@dataclass(frozen=True)
class Overrides:
    """What a command changes of the env it starts from; None keeps that env's value."""

    scene: Path | None = None
    """A scene TOML file: the cell to run in."""
    part: str | None = None
    backend: str | None = None
    actuator: str | None = None
    observation: str | None = None
    smoothing: str | None = None
    """One of :data:`SMOOTHINGS`. Given, or with a ``robot``, it replaces the env's smoothing (ruckig
    unless it says none); neither given keeps the env's."""
    robot: Path | None = None
    """A robot TOML file: the limits of ruckig smoothing."""
    parts: tuple[str, ...] = ()
    """Further parts the command uses (those it evaluates on), each checked to be in the scene."""


def resolve_spec(policy: EnvSpec | None, overrides: Overrides = Overrides()) -> EnvSpec:
    """The env of ``policy`` (the default env if None) with ``overrides`` applied, checked by :func:`check_spec`;
    :class:`SpecError` (or the scene's or robot file's error) naming what cannot be set up."""
    from pivotctl.robots.limits import load_limits
    from pivotctl.runs import EnvSpec
    from pivotctl.scene import load_scene

    o = overrides
    if o.smoothing is not None:
        _choice("smoothing", o.smoothing, SMOOTHINGS)
    spec = policy if policy is not None else EnvSpec(scene=load_scene(None))
    if o.scene is not None:
        spec = dataclasses.replace(spec, scene=load_scene(o.scene))
    changes = {name: getattr(o, name) for name in ("part", "backend", "actuator", "observation")}
    spec = dataclasses.replace(spec, **{name: value for name, value in changes.items() if value is not None})
    if o.smoothing is not None or o.robot is not None:
        if o.smoothing == "none" and o.robot is not None:
            raise SpecError("a robot file sets the limits of ruckig smoothing, and smoothing is none: choose ruckig or "
                            "give no robot file")
        limits = None if o.smoothing == "none" else load_limits(o.robot, spec.scene).to_dict()
        spec = dataclasses.replace(spec, smoothing=limits)
    for name in o.parts:
        _part(spec.scene, name)
    check_spec(spec)
    return spec


def check_spec(spec: EnvSpec) -> None:
    """Every rule of an env: known backend, actuator and observation, a part of the scene's, ruckig only on
    position setpoints and with limits that fit the cell, a target range within the joint's, a bounded
    start perturbation. :class:`SpecError` (or the scene's or limits' error) naming the first broken one."""
    from pivotctl.robots.limits import cell_limits

    scene = spec.scene
    if not isinstance(spec.part, str):
        raise SpecError(f"part must be a name, got {spec.part!r}")
    _part(scene, spec.part)
    for kind, value, known in (("backend", spec.backend, backend_names()), ("actuator", spec.actuator, actuators()),
                               ("observation", spec.observation, observation_modes())):
        if not isinstance(value, str):
            raise SpecError(f"{kind} must be a name, got {value!r}")
        _choice(kind, value, known)
    if spec.smoothing is not None:
        if not isinstance(spec.smoothing, dict):
            raise SpecError(f"smoothing must be a table of robot limits or null, got {spec.smoothing!r}")
        check_smoothing(spec.actuator)
        cell_limits(scene, spec.smoothing)
    target_range = spec.target_range
    if (not isinstance(target_range, list | tuple) or len(target_range) != 2
            or not all(finite_number(v) for v in target_range)):
        raise SpecError(f"target_range must be two finite numbers, got {target_range!r}")
    lo, hi, limit = *target_range, scene.arm.joint_limit_deg
    if not -limit <= lo <= hi <= limit:
        raise SpecError(f"target_range [{lo}, {hi}] must be increasing and within +-{limit} deg")
    if not finite_number(spec.init_noise) or not 0 <= spec.init_noise <= caps.INIT_NOISE_MAX_DEG:
        raise SpecError(f"init_noise must be a number in [0, {caps.INIT_NOISE_MAX_DEG:g}] deg, got {spec.init_noise!r}")


def check_target(spec: EnvSpec, target: float) -> None:
    """:class:`SpecError` unless ``target`` lies in the target range of ``spec``: the env's own check
    (:meth:`pivotctl.env.PivotEnv.check_target`), made before an env (and gymnasium) is."""
    lo, hi = (float(bound) for bound in spec.target_range)
    if math.isnan(target):
        raise SpecError("target must be a number of degrees, got nan")
    if not lo <= target <= hi:
        raise SpecError(f"target {target} deg is outside the target range [{lo}, {hi}] deg")


def check_smoothing(actuator: str) -> None:
    """Ruckig shapes position setpoints: :class:`SpecError` for smoothing with another actuator (the env's own
    check too)."""
    if actuator != "position":
        raise SpecError("ruckig smoothing shapes position setpoints; it needs the position actuator")


def check_demonstrations(demos: int, spec: EnvSpec) -> None:
    """Demonstrations come from the scripted teacher, which sets positions: :class:`SpecError` if ``demos``
    are asked of an env with another actuator."""
    if demos and spec.actuator != "position":
        raise SpecError(f"demos = {demos} need the scripted teacher, which sets positions: for the {spec.actuator} "
                        "actuator give demos = 0, or a preset without demonstrations (scratch or paper)")


def _part(scene: Scene, name: str) -> None:
    """:class:`SpecError` unless the scene's catalog has a part ``name``."""
    from pivotctl.scene import SceneError

    try:
        scene.part(name)
    except SceneError as exc:
        raise SpecError(str(exc)) from None


def _choice(kind: str, value: str, known: tuple[str, ...]) -> None:
    if value not in known:
        raise SpecError(f"unknown {kind} {value!r}; choose from {', '.join(known)}")


def finite_number(value: Any) -> bool:
    """Whether ``value`` (a JSON or TOML value) is a finite int or float, not a bool."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
