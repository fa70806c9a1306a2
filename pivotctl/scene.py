"""The physical cell and the part catalog, described once as plain data.

Every backend generates its own model from a :class:`Scene`; no number here is typed again in a
backend. Values come from the paper (sections 2.1 and 4.2) except where marked *calibrated*: the
paper's literal gripper (Kp = 80 N/m over 2.5 mm, at most 0.2 N) cannot hold a 0.82 kg part, so
the gripper gain, the fingertip shape and the joint damping were chosen by the probes recorded in
the docs (docs/concepts/cell.md, "Calibration").

A scene can be overridden from a TOML file whose tables mirror the dataclasses::

    [gripper]
    kp = 60000.0
    [randomize]        # per training episode
    part_mass = [0.4, 1.6]
    [parts.4]
    length = 0.15
    width = 0.09
    thickness = 0.004
    mass = 0.45
"""

from __future__ import annotations

import dataclasses
import functools
import math
import reprlib
import tomllib
import types
import typing
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from pivotctl import caps, files
from pivotctl.errors import InputError

T = TypeVar("T")


class SceneError(InputError):
    """A scene description (or a TOML override) that cannot describe a working cell."""


@dataclass(frozen=True)
class Arm:
    """The arm box B_main and its revolute joint R (axis parallel to the fingers' closing axis)."""

    joint_limit_deg: float = 40.0
    """Range of joint R, +- this many degrees (paper: 40)."""
    kp: float = 30.0
    """Position gain of the servo on R, N m/rad (paper: 30)."""
    damping: float = 1.5
    """*Calibrated*: viscous damping of R, N m s/rad; the paper gives none, and without it the
    P servo rings for seconds around every setpoint."""
    torque_gear: float = 20.0
    """Gear ratio of the motor in the torque-actuated variant (paper: 20); command in [-1, 1]."""
    tool_length: float = 0.10
    """Distance from joint R's axis down to the fingertips, m: swinging the wrist moves the grasp
    point on an arc, so the part feels inertial as well as gravity torques."""
    box_size: tuple[float, float, float] = (0.06, 0.05, 0.06)
    """Full extents (x, y, z) of B_main, m."""
    mass: float = 0.6
    """Mass of B_main with the gripper housing, kg."""


@dataclass(frozen=True)
class Gripper:
    """Two prismatic fingers B_upper and B_lower that close on the part's faces."""

    travel: float = 0.0025
    """Stroke of each finger, m (paper: 2.5 mm)."""
    clearance: float = 0.0004
    """*Calibrated*: free travel before a fingertip touches the part, m. Beyond it the servo's
    position error becomes grip force, so the stroke maps onto 0 to about kp*(travel-clearance) N."""
    kp: float = 60000.0
    """*Calibrated*: finger position gain, N/m (paper: 80, which grips with 0.2 N at most).
    60 N/mm gives about 100 N per fingertip at full closure (126 N nominal, less the contact's give),
    enough to carry part 3 through a 40 deg swing, while 0.19-0.25 of the stroke gives the 3-10 N
    loose grip in which the parts turn."""
    damping: float = 300.0
    """*Calibrated*: finger joint damping, N s/m: with the armature, a well-damped finger servo."""
    armature: float = 0.5
    """*Calibrated*: reflected drive inertia of each finger, kg. Real gripper drives have it, and it
    keeps the stiff finger servo stable at the physics step (natural frequency ~350 rad/s)."""
    finger_mass: float = 0.05
    """Mass of each finger, kg."""
    tip_radius: float = 0.003
    """Fingertips are spheres: a point contact whose torsional friction governs the turn."""


@dataclass(frozen=True)
class Contact:
    """Friction between fingertips and part (paper: sliding 0.85, torsional 0.004)."""

    sliding: float = 0.85
    torsional: float = 0.004
    """Torsional friction, m: torque capacity per contact = torsional * normal force."""
    rolling: float = 0.0001


@dataclass(frozen=True)
class Sim:
    """Time steps. The control step (decision period) is a whole number of physics steps."""

    physics_dt: float = 0.002
    """Physics step, s (MuJoCo's default)."""
    control_dt: float = 0.01
    """Decision period, s: 4000 steps give 40 s of simulated time, about ten times what a pivot
    takes, and the 120-step hold is 1.2 s of standing still in the zone."""
    noslip_iterations: int = 20
    """MuJoCo's noslip solver: without it friction creeps under sustained load and a closed grip
    slips tens of degrees during a slow sweep."""
    gravity: float = -9.81
    settle_time: float = 0.1
    """At reset the arm is held still this long (s) while the grip builds, before the clock starts."""

    @property
    def n_substeps(self) -> int:
        """Physics steps per control step."""
        return round(self.control_dt / self.physics_dt)


@dataclass(frozen=True)
class Part:
    """A flat part, gripped on its large faces near its top edge, hanging below the fingertips."""

    length: float
    """Extent along the hanging direction, m."""
    width: float
    """Extent across it, m."""
    thickness: float
    """Extent along the finger axis, m."""
    mass: float
    """kg."""
    grasp_from_top: float = 0.02
    """Distance of the grasp point below the part's top edge, m."""

    @property
    def grasp_offset(self) -> float:
        """Distance from the grasp point down to the centre of mass, m (the pendulum length)."""
        return self.length / 2 - self.grasp_from_top


@dataclass(frozen=True)
class Task:
    """Episode rules (paper section 3)."""

    target_min_deg: float = -40.0
    target_max_deg: float = 40.0
    max_steps: int = 4000
    hold_steps: int = 120
    drop_distance: float = 0.01
    """The part counts as dropped once its grasp point is this far (m) from the fingertips."""


@dataclass(frozen=True)
class Randomize:
    """Domain randomization: each training episode draws the cell anew, uniformly within these ranges.

    The ranges are factors on the nominal values (``(1.0, 1.0)`` leaves a value alone), except the
    latency (control steps by which actions take effect, 0 to ``latency_max``) and the observation
    noise (standard deviation of the angles the policy sees, deg).
    """

    part_mass: tuple[float, float] = (1.0, 1.0)
    part_length: tuple[float, float] = (1.0, 1.0)
    part_width: tuple[float, float] = (1.0, 1.0)
    sliding: tuple[float, float] = (1.0, 1.0)
    torsional: tuple[float, float] = (1.0, 1.0)
    arm_kp: tuple[float, float] = (1.0, 1.0)
    gripper_kp: tuple[float, float] = (1.0, 1.0)
    latency_max: int = 0
    observation_noise: float = 0.0

    @property
    def active(self) -> bool:
        """Whether anything is randomized."""
        return self != Randomize()


PAPER_PARTS: dict[str, Part] = {
    "1": Part(length=0.215, width=0.120, thickness=0.004, mass=0.82),
    "2": Part(length=0.120, width=0.100, thickness=0.004, mass=0.38),
    "3": Part(length=0.180, width=0.220, thickness=0.004, mass=1.27),
}
"""The paper's catalog: part 1 is the training part, parts 2 and 3 test generalization."""


@dataclass(frozen=True)
class Scene:
    """The whole cell: one source of truth for every backend."""

    arm: Arm = field(default_factory=Arm)
    gripper: Gripper = field(default_factory=Gripper)
    contact: Contact = field(default_factory=Contact)
    sim: Sim = field(default_factory=Sim)
    task: Task = field(default_factory=Task)
    randomize: Randomize = field(default_factory=Randomize)
    parts: dict[str, Part] = field(default_factory=lambda: dict(PAPER_PARTS))

    def part(self, name: str | int) -> Part:
        """The catalog part called ``name``; raises :class:`SceneError` for an unknown one."""
        key = str(name)
        if key not in self.parts:
            raise SceneError(f"unknown part {key!r}; the scene has parts {', '.join(sorted(self.parts))}")
        return self.parts[key]


_NON_NEGATIVE = {"arm.damping", "gripper.clearance", "gripper.damping", "gripper.armature", "contact.torsional",
                 "contact.rolling", "sim.noslip_iterations", "sim.settle_time", "randomize.latency_max",
                 "randomize.observation_noise"}
"""Fields that may be zero; every other size, mass, gain and time must be positive."""
_SIGNED = {"sim.gravity", "task.target_min_deg", "task.target_max_deg"}
"""Fields checked by the consistency rules rather than by sign."""
_FACTORS = {f"randomize.{name}" for name in ("part_mass", "part_length", "part_width", "sliding", "torsional", "arm_kp",
                                              "gripper_kp")}
_RANGES: dict[str, tuple[float, float]] = {
    "arm.joint_limit_deg": (0.0, 180.0), "arm.kp": (0.0, caps.GAIN_MAX), "arm.damping": (0.0, caps.DAMPING_MAX),
    "arm.torque_gear": (0.0, caps.GAIN_MAX), "arm.tool_length": caps.LENGTH_M, "arm.box_size": caps.LENGTH_M,
    "arm.mass": caps.MASS_KG,
    "gripper.travel": caps.LENGTH_M, "gripper.clearance": (0.0, caps.LENGTH_M[1]), "gripper.kp": (0.0, caps.GAIN_MAX),
    "gripper.damping": (0.0, caps.DAMPING_MAX), "gripper.armature": (0.0, caps.MASS_KG[1]),
    "gripper.finger_mass": caps.MASS_KG, "gripper.tip_radius": caps.LENGTH_M,
    "contact.sliding": (0.0, caps.FRICTION_MAX), "contact.torsional": (0.0, caps.LENGTH_M[1]),
    "contact.rolling": (0.0, caps.LENGTH_M[1]),
    "sim.physics_dt": caps.PHYSICS_DT_S, "sim.control_dt": (caps.PHYSICS_DT_S[0], caps.CONTROL_DT_MAX_S),
    "sim.noslip_iterations": (0, caps.SOLVER_ITERATIONS_MAX), "sim.settle_time": (0.0, caps.SETTLE_TIME_MAX_S),
    "task.max_steps": (1, caps.EPISODE_STEPS_MAX), "task.hold_steps": (1, caps.EPISODE_STEPS_MAX),
    "task.drop_distance": caps.LENGTH_M,
    "randomize.latency_max": (0, caps.LATENCY_STEPS_MAX), "randomize.observation_noise": (0.0, caps.NOISE_DEG_MAX),
    "parts.length": caps.LENGTH_M, "parts.width": caps.LENGTH_M, "parts.thickness": caps.LENGTH_M,
    "parts.mass": caps.MASS_KG, "parts.grasp_from_top": caps.LENGTH_M,
} | dict.fromkeys(_FACTORS, caps.FACTOR)
"""The range of every field but the signed ones, in the field's unit (:mod:`pivotctl.caps` says why each bound)."""


def _numbers(scene: Scene) -> Iterator[tuple[str, str, float]]:
    """Every number in ``scene``: its dotted TOML name, the field's key in :data:`_RANGES`, its value."""
    sections: list[tuple[str, str, Any]] = [(f.name, f.name, getattr(scene, f.name)) for f in dataclasses.fields(scene)
                                            if f.name != "parts"]
    sections += [(f"parts.{name}", "parts", part) for name, part in scene.parts.items()]
    for where, kind, section in sections:
        for f in dataclasses.fields(section):
            value = getattr(section, f.name)
            for i, v in enumerate(value) if isinstance(value, tuple) else [(None, value)]:
                yield (f"{where}.{f.name}" if i is None else f"{where}.{f.name}[{i}]"), f"{kind}.{f.name}", v


def validate(scene: Scene) -> Scene:
    """Check that ``scene`` describes a cell that can work; raise :class:`SceneError` naming the value."""
    if not scene.parts:
        raise SceneError("the scene has no parts")
    for key, base, value in _numbers(scene):
        if not math.isfinite(value):
            raise SceneError(f"{key} must be a finite number, got {value}")
        if base in _SIGNED:
            continue
        low, high = _RANGES[base]
        if base in _NON_NEGATIVE and value < 0:
            raise SceneError(f"{key} must be zero or positive, got {value}")
        if base not in _NON_NEGATIVE and value <= 0:
            raise SceneError(f"{key} must be positive, got {value}")
        if not low <= value <= high:
            raise SceneError(f"{key} must be between {low:g} and {high:g}, got {value:g}")
    _check_consistency(scene)
    return scene


def _check_consistency(scene: Scene) -> None:
    """The rules that relate several values."""
    arm, sim, task = scene.arm, scene.sim, scene.task
    if arm.tool_length <= arm.box_size[2]:
        raise SceneError("arm.tool_length must exceed arm.box_size[2]: the fingers hang below the arm's box")
    if scene.gripper.clearance >= scene.gripper.travel:
        raise SceneError("gripper.clearance must be smaller than gripper.travel, or the fingers never reach the part")
    _check_sim(sim, task)
    lo, hi, limit = task.target_min_deg, task.target_max_deg, arm.joint_limit_deg
    if not -limit <= lo < hi <= limit:
        raise SceneError(f"task target range [{lo}, {hi}] must be increasing and within the joint limit +-{limit} deg")
    for f in dataclasses.fields(Randomize):
        value = getattr(scene.randomize, f.name)
        if isinstance(value, tuple) and not value[0] <= value[1]:
            raise SceneError(f"randomize.{f.name} must be a range [low, high] with low <= high, got {list(value)}")
    if task.hold_steps >= task.max_steps:
        raise SceneError("task.hold_steps must be smaller than task.max_steps")
    shortest = min(1.0, scene.randomize.part_length[0])
    for name, part in scene.parts.items():
        if part.grasp_from_top >= part.length * shortest / 2:
            raise SceneError(f"parts.{name}.grasp_from_top must be less than half the part's length"
                             + (" at the smallest randomized length" if shortest < 1 else ""))


def _check_sim(sim: Sim, task: Task) -> None:
    """The time steps fit together, gravity points down, and an episode's work is bounded (see :mod:`pivotctl.caps`)."""
    ratio = sim.control_dt / sim.physics_dt
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        raise SceneError(f"sim.control_dt ({sim.control_dt}) must be a whole multiple of sim.physics_dt ({sim.physics_dt})")
    if round(ratio) > caps.SUBSTEPS_MAX:
        raise SceneError(f"sim.control_dt / sim.physics_dt must be at most {caps.SUBSTEPS_MAX} physics steps per "
                         f"control step, got {round(ratio)}")
    if not -caps.GRAVITY_MAX <= sim.gravity < 0:
        raise SceneError(f"sim.gravity must be negative (downwards) and at least -{caps.GRAVITY_MAX:g}, got {sim.gravity}")
    if task.max_steps * sim.control_dt > caps.DURATION_MAX_S:
        raise SceneError(f"an episode (task.max_steps x sim.control_dt) must last at most {caps.DURATION_MAX_S:g} s, "
                         f"got {task.max_steps * sim.control_dt:g} s")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _convert(value: Any, kind: str, key: str) -> Any:
    """A TOML value as the field type ``kind`` (the annotation's text), or :class:`SceneError`."""
    if kind.startswith("tuple"):
        size = kind.count("float")
        if not isinstance(value, list) or len(value) != size or not all(_is_number(v) for v in value):
            raise SceneError(f"{key} must be a list of {size} numbers, got {reprlib.repr(value)}")
        return tuple(_float(v, key) for v in value)
    if not _is_number(value):
        raise SceneError(f"{key} must be a number, got {reprlib.repr(value)}")
    number = _float(value, key)
    if kind == "int":
        if not math.isfinite(number) or number != int(number):
            raise SceneError(f"{key} must be a whole number, got {reprlib.repr(value)}")
        return int(number)
    return number


def _float(value: int | float, key: str) -> float:
    """``value`` as a float; :class:`SceneError` for an integer too large for one (TOML and JSON allow them)."""
    try:
        return float(value)
    except OverflowError:
        raise SceneError(f"{key} must be a finite number, got an integer beyond the floats' range") from None


def _build(cls: type, table: Any, where: str) -> Any:
    """Instantiate dataclass ``cls`` from a TOML table, refusing keys it does not have."""
    if not isinstance(table, dict):
        raise SceneError(f"[{where}] must be a table")
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise SceneError(f"unknown key {where}.{unknown[0]} (known: {', '.join(names)})")
    values = {key: _convert(value, names[key].type, f"{where}.{key}") for key, value in table.items()}
    missing = [f.name for f in dataclasses.fields(cls) if f.name not in values
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise SceneError(f"[{where}] is missing {', '.join(missing)}")
    return cls(**values)


def _merge(base: Any, table: Any, where: str) -> Any:
    """``base`` with the fields named in ``table`` replaced."""
    merged = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
    if not isinstance(table, dict):
        raise SceneError(f"[{where}] must be a table")
    merged.update(table)
    return _build(type(base), {k: list(v) if isinstance(v, tuple) else v for k, v in merged.items()}, where)


def scene_from_dict(data: dict[str, Any], source: str = "scene") -> Scene:
    """The default scene with the overrides in ``data`` (tables as in a scene TOML file, a run file or
    JSON), validated."""
    if not isinstance(data, dict):
        raise SceneError(f"{source} must be a table of tables, got {type(data).__name__}")
    scene = Scene()
    sections = {f.name for f in dataclasses.fields(Scene)}
    unknown = sorted(set(data) - sections)
    if unknown:
        raise SceneError(f"unknown table [{unknown[0]}] in {source} (known: {', '.join(sorted(sections))})")
    changes: dict[str, Any] = {}
    for name in ("arm", "gripper", "contact", "sim", "task", "randomize"):
        if name in data:
            changes[name] = _merge(getattr(scene, name), data[name], name)
    if "parts" in data:
        parts = dict(scene.parts)
        if not isinstance(data["parts"], dict):
            raise SceneError("[parts] must be a table of parts")
        for key, table in data["parts"].items():
            where = f"parts.{key}"
            parts[key] = _merge(parts[key], table, where) if key in parts else _build(Part, table, where)
        changes["parts"] = parts
    return validate(dataclasses.replace(scene, **changes))


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    """``scene`` as plain tables, the inverse of :func:`scene_from_dict` (for run files and JSON)."""
    return {f.name: dataclasses.asdict(getattr(scene, f.name)) for f in dataclasses.fields(scene) if f.name != "parts"} | {
        "parts": {name: dataclasses.asdict(part) for name, part in scene.parts.items()}}


def read_toml(path: Path, what: str, error: type[ValueError]) -> dict[str, Any]:
    """The tables of the TOML file at ``path``; ``error`` naming ``what`` the file is if it cannot be read.

    Only a regular file of at most :data:`pivotctl.caps.TOML_BYTES_MAX` is read (:mod:`pivotctl.files`). A
    leading byte-order mark (as some Windows editors save UTF-8) is dropped: TOML itself does not allow one.
    """
    text = files.read_text(path, caps.TOML_BYTES_MAX, what, error).removeprefix("\ufeff")
    try:
        return tomllib.loads(text)
    except (ValueError, RecursionError) as exc:  # TOMLDecodeError, and the parser's integer and nesting limits
        raise error(f"malformed TOML in {path}: {exc}") from None


_PHRASES = {
    "greater_than_equal": "must be at least {ge:g}", "less_than_equal": "must be at most {le:g}",
    "greater_than": "must be above {gt:g}", "less_than": "must be below {lt:g}",
    "int_type": "must be a whole number", "int_from_float": "must be a whole number",
    "float_type": "must be a finite number", "finite_number": "must be a finite number",
    "string_type": "must be a string", "tuple_type": "must be a list", "list_type": "must be a list",
    "too_short": "must list at least {min_length}", "too_long": "must list at most {max_length}",
}
"""How a refusal words each kind of pydantic error (its context filled in); any other keeps pydantic's words."""


def validated(kind: type[T], tables: Any, source: str, error: type[InputError]) -> T:
    """``tables`` (a TOML file's, as :func:`read_toml` gives them) as the dataclass ``kind``, each value checked
    by pydantic against the type and bounds its field declares (``Annotated[float, Strict(), Field(ge=..)]``),
    and no key but the fields' (``__pydantic_config__ = ConfigDict(extra="forbid")``). ``error`` names the
    first value that does not fit, in one line. The robot file's tables are read so."""
    from pydantic import ValidationError

    try:
        return _adapter(kind).validate_python(tables)
    except ValidationError as exc:
        problem = exc.errors(include_url=False)[0]
    loc = problem["loc"]
    key = "".join(f"[{part}]" if isinstance(part, int) else f".{part}" for part in loc).lstrip(".")
    if problem["type"] in ("unexpected_keyword_argument", "extra_forbidden"):
        table = _annotation_at(kind, loc[:-1])
        known = f" (known: {', '.join(f.name for f in dataclasses.fields(table))})" if dataclasses.is_dataclass(table) else ""
        raise error(f"unknown key {key} in {source}{known}")
    if problem["type"] in ("dataclass_type", "dataclass_args_type", "dict_type"):
        raise error(f"[{key}] in {source} must be a table")
    bounds = _bounds(_annotation_at(kind, loc))
    if problem["type"] in ("greater_than_equal", "less_than_equal") and len(bounds) == 2:
        words = "must be between {:g} and {:g}".format(*bounds)
    elif phrase := _PHRASES.get(problem["type"]):
        words = phrase.format(**problem.get("ctx", {}))
    else:
        words = problem["msg"].removeprefix("Value error, ")
    raise error(f"{key} in {source} {words}, got {reprlib.repr(problem['input'])}")


def _annotation_at(kind: Any, loc: tuple[Any, ...]) -> Any:
    """The annotation of the field at ``loc`` (names of nested dataclass fields) under the dataclass ``kind``, with
    ``| None`` taken off; None where ``loc`` leads out of the dataclasses."""
    for part in loc:
        kind = typing.get_type_hints(kind, include_extras=True).get(part) if dataclasses.is_dataclass(kind) else None
        if kind is None:
            return None
        options = [arg for arg in typing.get_args(kind) if arg is not type(None)]
        if typing.get_origin(kind) in (typing.Union, types.UnionType) and len(options) == 1:
            kind = options[0]
    return kind


def _bounds(annotation: Any) -> tuple[float, ...]:
    """The lower and upper bound (``ge``, ``le``) an ``Annotated`` field declares: both, or fewer."""
    found = {}
    for meta in getattr(annotation, "__metadata__", ()):
        for constraint in getattr(meta, "metadata", [meta]):
            for name in ("ge", "le"):
                if getattr(constraint, name, None) is not None:
                    found[name] = getattr(constraint, name)
    return tuple(found[name] for name in ("ge", "le") if name in found)


@functools.cache
def _adapter(kind: type) -> Any:
    """pydantic's validator of the dataclass ``kind`` (built once: building one takes milliseconds)."""
    from pydantic import TypeAdapter

    return TypeAdapter(kind)


def load_scene(path: str | Path | None = None) -> Scene:
    """The default scene, with the overrides of the TOML file at ``path`` if one is given."""
    if path is None:
        return validate(Scene())
    return scene_from_dict(read_toml(Path(path), "scene file", SceneError), str(path))
