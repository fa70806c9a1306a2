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
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from annotated_types import Interval

from pivotctl import caps
from pivotctl.errors import InputError
from pivotctl.tables import TABLE, read_toml, validated

Length = Annotated[float, Interval(ge=caps.LENGTH_M[0], le=caps.LENGTH_M[1])]
"""m; every number of a scene is given in SI units, a whole number taken for a float (:mod:`pivotctl.caps` says
why each bound)."""
Gap = Annotated[float, Interval(ge=0, le=caps.LENGTH_M[1])]
"""m, and may be zero."""
Mass = Annotated[float, Interval(ge=caps.MASS_KG[0], le=caps.MASS_KG[1])]
Inertia = Annotated[float, Interval(ge=0, le=caps.MASS_KG[1])]
"""kg, and may be zero."""
Gain = Annotated[float, Interval(gt=0, le=caps.GAIN_MAX)]
Damping = Annotated[float, Interval(ge=0, le=caps.DAMPING_MAX)]
Friction = Annotated[float, Interval(gt=0, le=caps.FRICTION_MAX)]
Angle = Annotated[float, Interval(gt=0, le=180)]
"""deg."""
SignedAngle = Annotated[float, Interval(ge=-180, le=180)]
Steps = Annotated[int, Interval(ge=1, le=caps.EPISODE_STEPS_MAX)]
Factor = Annotated[float, Interval(ge=caps.FACTOR[0], le=caps.FACTOR[1])]
"""A factor on a nominal value."""


class SceneError(InputError):
    """A scene description (or a TOML override) that cannot describe a working cell."""


@dataclass(frozen=True)
class Arm:
    """The arm box B_main and its revolute joint R (axis parallel to the fingers' closing axis)."""

    __pydantic_config__ = TABLE

    joint_limit_deg: Angle = 40.0
    """Range of joint R, +- this many degrees (paper: 40)."""
    kp: Gain = 30.0
    """Position gain of the servo on R, N m/rad (paper: 30)."""
    damping: Damping = 1.5
    """*Calibrated*: viscous damping of R, N m s/rad; the paper gives none, and without it the
    P servo rings for seconds around every setpoint."""
    torque_gear: Gain = 20.0
    """Gear ratio of the motor in the torque-actuated variant (paper: 20); command in [-1, 1]."""
    tool_length: Length = 0.10
    """Distance from joint R's axis down to the fingertips, m: swinging the wrist moves the grasp
    point on an arc, so the part feels inertial as well as gravity torques."""
    box_size: tuple[Length, Length, Length] = (0.06, 0.05, 0.06)
    """Full extents (x, y, z) of B_main, m."""
    mass: Mass = 0.6
    """Mass of B_main with the gripper housing, kg."""


@dataclass(frozen=True)
class Gripper:
    """Two prismatic fingers B_upper and B_lower that close on the part's faces."""

    __pydantic_config__ = TABLE

    travel: Length = 0.0025
    """Stroke of each finger, m (paper: 2.5 mm)."""
    clearance: Gap = 0.0004
    """*Calibrated*: free travel before a fingertip touches the part, m. Beyond it the servo's
    position error becomes grip force, so the stroke maps onto 0 to about kp*(travel-clearance) N."""
    kp: Gain = 60000.0
    """*Calibrated*: finger position gain, N/m (paper: 80, which grips with 0.2 N at most).
    60 N/mm gives about 100 N per fingertip at full closure (126 N nominal, less the contact's give),
    enough to carry part 3 through a 40 deg swing, while 0.19-0.25 of the stroke gives the 3-10 N
    loose grip in which the parts turn."""
    damping: Damping = 300.0
    """*Calibrated*: finger joint damping, N s/m: with the armature, a well-damped finger servo."""
    armature: Inertia = 0.5
    """*Calibrated*: reflected drive inertia of each finger, kg. Real gripper drives have it, and it
    keeps the stiff finger servo stable at the physics step (natural frequency ~350 rad/s)."""
    finger_mass: Mass = 0.05
    """Mass of each finger, kg."""
    tip_radius: Length = 0.003
    """Fingertips are spheres: a point contact whose torsional friction governs the turn."""


@dataclass(frozen=True)
class Contact:
    """Friction between fingertips and part (paper: sliding 0.85, torsional 0.004)."""

    __pydantic_config__ = TABLE

    sliding: Friction = 0.85
    torsional: Gap = 0.004
    """Torsional friction, m: torque capacity per contact = torsional * normal force."""
    rolling: Gap = 0.0001


@dataclass(frozen=True)
class Sim:
    """Time steps. The control step (decision period) is a whole number of physics steps."""

    __pydantic_config__ = TABLE

    physics_dt: Annotated[float, Interval(ge=caps.PHYSICS_DT_S[0], le=caps.PHYSICS_DT_S[1])] = 0.002
    """Physics step, s (MuJoCo's default)."""
    control_dt: Annotated[float, Interval(ge=caps.PHYSICS_DT_S[0], le=caps.CONTROL_DT_MAX_S)] = 0.01
    """Decision period, s: 4000 steps give 40 s of simulated time, about ten times what a pivot
    takes, and the 120-step hold is 1.2 s of standing still in the zone."""
    noslip_iterations: Annotated[int, Interval(ge=0, le=caps.SOLVER_ITERATIONS_MAX)] = 20
    """MuJoCo's noslip solver: without it friction creeps under sustained load and a closed grip
    slips tens of degrees during a slow sweep."""
    gravity: Annotated[float, Interval(ge=-caps.GRAVITY_MAX, lt=0)] = -9.81
    """m/s^2, downwards."""
    settle_time: Annotated[float, Interval(ge=0, le=caps.SETTLE_TIME_MAX_S)] = 0.1
    """At reset the arm is held still this long (s) while the grip builds, before the clock starts."""

    @property
    def n_substeps(self) -> int:
        """Physics steps per control step."""
        return round(self.control_dt / self.physics_dt)


@dataclass(frozen=True)
class Part:
    """A flat part, gripped on its large faces near its top edge, hanging below the fingertips."""

    __pydantic_config__ = TABLE

    length: Length
    """Extent along the hanging direction, m."""
    width: Length
    """Extent across it, m."""
    thickness: Length
    """Extent along the finger axis, m."""
    mass: Mass
    """kg."""
    grasp_from_top: Length = 0.02
    """Distance of the grasp point below the part's top edge, m."""

    @property
    def grasp_offset(self) -> float:
        """Distance from the grasp point down to the centre of mass, m (the pendulum length)."""
        return self.length / 2 - self.grasp_from_top


@dataclass(frozen=True)
class Task:
    """Episode rules (paper section 3)."""

    __pydantic_config__ = TABLE

    target_min_deg: SignedAngle = -40.0
    target_max_deg: SignedAngle = 40.0
    max_steps: Steps = 4000
    hold_steps: Steps = 120
    drop_distance: Length = 0.01
    """The part counts as dropped once its grasp point is this far (m) from the fingertips."""


@dataclass(frozen=True)
class Randomize:
    """Domain randomization: each training episode draws the cell anew, uniformly within these ranges.

    The ranges are factors on the nominal values (``(1.0, 1.0)`` leaves a value alone), except the
    latency (control steps by which actions take effect, 0 to ``latency_max``) and the observation
    noise (standard deviation of the angles the policy sees, deg).
    """

    __pydantic_config__ = TABLE

    part_mass: tuple[Factor, Factor] = (1.0, 1.0)
    part_length: tuple[Factor, Factor] = (1.0, 1.0)
    part_width: tuple[Factor, Factor] = (1.0, 1.0)
    sliding: tuple[Factor, Factor] = (1.0, 1.0)
    torsional: tuple[Factor, Factor] = (1.0, 1.0)
    arm_kp: tuple[Factor, Factor] = (1.0, 1.0)
    gripper_kp: tuple[Factor, Factor] = (1.0, 1.0)
    latency_max: Annotated[int, Interval(ge=0, le=caps.LATENCY_STEPS_MAX)] = 0
    observation_noise: Annotated[float, Interval(ge=0, le=caps.NOISE_DEG_MAX)] = 0.0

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
PART_NAME = re.compile(r"[A-Za-z0-9_-]{1,32}")
"""What a part may be called: a part's name goes into the names of run folders, recordings and figures, so
it holds no path separator, no space, no markup and no line break."""


@dataclass(frozen=True)
class Scene:
    """The whole cell: one source of truth for every backend."""

    __pydantic_config__ = TABLE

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


def validate(scene: Scene) -> Scene:
    """Check that ``scene`` describes a cell that can work: every value of its declared type and range
    (:func:`pivotctl.tables.validated`), and the rules that relate several; raise :class:`SceneError` naming
    the value."""
    return _check_consistency(validated(Scene, scene_to_dict(scene), "", SceneError))


def _check_consistency(scene: Scene) -> Scene:
    """``scene`` if it keeps the rules that relate several values."""
    if not scene.parts:
        raise SceneError("the scene has no parts")
    for name in scene.parts:
        if not PART_NAME.fullmatch(name):
            raise SceneError(f"part name {name!r} must be 1 to 32 letters, digits, _ or -: it names run folders "
                             "and files")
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
    return scene


def _check_sim(sim: Sim, task: Task) -> None:
    """The time steps fit together, and an episode's work is bounded (see :mod:`pivotctl.caps`)."""
    ratio = sim.control_dt / sim.physics_dt
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        raise SceneError(f"sim.control_dt ({sim.control_dt}) must be a whole multiple of sim.physics_dt ({sim.physics_dt})")
    if round(ratio) > caps.SUBSTEPS_MAX:
        raise SceneError(f"sim.control_dt / sim.physics_dt must be at most {caps.SUBSTEPS_MAX} physics steps per "
                         f"control step, got {round(ratio)}")
    if task.max_steps * sim.control_dt > caps.DURATION_MAX_S:
        raise SceneError(f"an episode (task.max_steps x sim.control_dt) must last at most {caps.DURATION_MAX_S:g} s, "
                         f"got {task.max_steps * sim.control_dt:g} s")


def scene_from_dict(data: dict[str, Any], source: str = "scene") -> Scene:
    """The default scene with the overrides in ``data`` (tables as in a scene TOML file, a run file or
    JSON: a table names only the values it changes, a new part all of its own), validated."""
    if not isinstance(data, dict):
        raise SceneError(f"{source} must be a table of tables, got {type(data).__name__}")
    return _check_consistency(validated(Scene, _overlay(scene_to_dict(Scene()), data), source, SceneError))


def _overlay(base: Any, changes: Any) -> Any:
    """``base`` with ``changes`` laid over it, table by table."""
    if not isinstance(base, dict) or not isinstance(changes, dict):
        return changes
    return base | {key: _overlay(base[key], value) if key in base else value for key, value in changes.items()}


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    """``scene`` as plain tables, the inverse of :func:`scene_from_dict` (for run files and JSON)."""
    return {f.name: dataclasses.asdict(getattr(scene, f.name)) for f in dataclasses.fields(scene) if f.name != "parts"} | {
        "parts": {name: dataclasses.asdict(part) for name, part in scene.parts.items()}}


def load_scene(path: str | Path | None = None) -> Scene:
    """The default scene, with the overrides of the TOML file at ``path`` if one is given."""
    if path is None:
        return _check_consistency(Scene())
    return scene_from_dict(read_toml(Path(path), "scene file", SceneError), str(path))
