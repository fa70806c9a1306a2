"""The robot's limits: the driver's cycle and, per streamed joint, its range, velocity, acceleration and jerk.

The cell streams two joints: the wrist joint ``R`` (rad) and the gripper's ``finger`` stroke (m,
0 open to the scene's travel closed). The defaults describe a wrist like a UR e-series' at 500 Hz
(RTDE servoj) and a small electric gripper; a TOML file overrides any of them::

    period = 0.004          # s: ABB EGM at 250 Hz (the policy acts every 3 and 2 cycles in turn)
    [R]
    max_velocity = 2.0      # rad/s
    [finger]
    max_jerk = 100.0        # m/s^3

The cycle must be a whole number of physics steps and at most the control step; the policy acts on
the first cycle at or after each control step (:func:`cycles_in_step`), in deploy as in training.
Position limits default to the cell's own (joint R's +-limit, the finger's travel), so the robot
and the simulated cell never disagree about where a joint can go.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

from annotated_types import Interval

from pivotctl import caps
from pivotctl.errors import InputError
from pivotctl.robots.connections import EGM_PERIOD, TABLES, check_egm_period
from pivotctl.scene import Scene
from pivotctl.tables import TABLE, read_toml, validated

if TYPE_CHECKING:
    import numpy as np  # imported where the limits become arrays (a deploy's smoother), not to read a file

JOINTS = ("R", "finger")
"""The streamed joints, in setpoint order."""
UNITS = {"R": "rad", "finger": "m"}
"""Each joint's position unit (velocities per s, accelerations per s^2, jerks per s^3)."""


class LimitsError(InputError):
    """A robot limits description that cannot be used."""


@dataclass(frozen=True)
class JointLimits:
    """One joint's limits, in its own unit (rad for R, m for the finger)."""

    lower: float
    upper: float
    max_velocity: float
    max_acceleration: float
    max_jerk: float


_DEFAULT_RATES = {
    # A wrist joint: 180 deg/s, 40 rad/s^2, 2000 rad/s^3; the arm gets across +-40 deg in about 0.5 s.
    "R": {"max_velocity": math.pi, "max_acceleration": 40.0, "max_jerk": 2000.0},
    # A finger: its 2.5 mm stroke in about 70 ms.
    "finger": {"max_velocity": 0.05, "max_acceleration": 2.0, "max_jerk": 200.0},
}
DEFAULT_PERIOD = 0.002
"""The driver's cycle, s (500 Hz, as UR RTDE servoj)."""


@dataclass(frozen=True)
class RobotLimits:
    """The driver's fixed cycle and each joint's limits, in :data:`JOINTS` order."""

    period: float
    joints: dict[str, JointLimits]

    def array(self, field: str) -> np.ndarray:
        """One limit for every joint, as an array in setpoint order."""
        import numpy as np

        return np.array([getattr(self.joints[name], field) for name in JOINTS])

    def to_dict(self) -> dict[str, Any]:
        """Plain tables, as in a limits file (for run files and reports)."""
        return {"period": self.period} | {name: dataclasses.asdict(j) for name, j in self.joints.items()}


_WRIST_MAX, _FINGER_MAX = caps.JOINT_POSITION_MAX["R"], caps.JOINT_POSITION_MAX["finger"]
Period = Annotated[float, Interval(ge=caps.DRIVER_PERIOD_S[0], le=caps.DRIVER_PERIOD_S[1])]
"""s; a whole number is taken too, as every number of the file (:mod:`pivotctl.caps` says why each range)."""
Velocity = Annotated[float, Interval(ge=caps.VELOCITY[0], le=caps.VELOCITY[1])]
"""The joint's unit per s (its acceleration per s^2, its jerk per s^3)."""
Acceleration = Annotated[float, Interval(ge=caps.ACCELERATION[0], le=caps.ACCELERATION[1])]
Jerk = Annotated[float, Interval(ge=caps.JERK[0], le=caps.JERK[1])]
WristPosition = Annotated[float, Interval(ge=-_WRIST_MAX, le=_WRIST_MAX)]
FingerPosition = Annotated[float, Interval(ge=-_FINGER_MAX, le=_FINGER_MAX)]


@dataclass(frozen=True)
class _Rates:
    """What a limits file may set of a joint's rates (None: the default)."""

    __pydantic_config__ = TABLE

    max_velocity: Velocity | None = None
    max_acceleration: Acceleration | None = None
    max_jerk: Jerk | None = None


@dataclass(frozen=True)
class _WristTable(_Rates):
    """``[R]``: joint R's rates and range, rad (None: the default, the scene's +-joint limit)."""

    lower: WristPosition | None = None
    upper: WristPosition | None = None


@dataclass(frozen=True)
class _FingerTable(_Rates):
    """``[finger]``: the finger's rates and range, m (None: the default, the scene's travel)."""

    lower: FingerPosition | None = None
    upper: FingerPosition | None = None


@dataclass(frozen=True)
class _LimitsTables:
    """The tables of a limits file, each value within its range."""

    __pydantic_config__ = TABLE

    period: Period = DEFAULT_PERIOD
    R: _WristTable = _WristTable()
    finger: _FingerTable = _FingerTable()


def cell_limits(scene: Scene, overrides: dict[str, Any] | None = None, source: str = "limits") -> RobotLimits:
    """The default limits for ``scene``'s cell with ``overrides`` (tables as in a limits file), validated."""
    if not isinstance(overrides, dict | None):
        raise LimitsError(f"{source} must be a table of limits, got {type(overrides).__name__}")
    tables = validated(_LimitsTables, overrides or {}, source, LimitsError)
    ranges = {"R": (-math.radians(scene.arm.joint_limit_deg), math.radians(scene.arm.joint_limit_deg)),
              "finger": (0.0, scene.gripper.travel)}
    joints = {}
    for name in JOINTS:
        given = {key: value for key, value in dataclasses.asdict(getattr(tables, name)).items() if value is not None}
        values = {"lower": ranges[name][0], "upper": ranges[name][1]} | _DEFAULT_RATES[name] | given
        if not values["lower"] < values["upper"]:
            raise LimitsError(f"{name}.lower must be below {name}.upper in {source}")
        joints[name] = JointLimits(**values)
    _check_period(tables.period, scene, source)
    return RobotLimits(period=tables.period, joints=joints)


def load_limits(path: str | Path | None, scene: Scene, defaults: dict[str, Any] | None = None) -> RobotLimits:
    """The limits for ``scene``: the built-in ones, overridden by ``defaults`` (tables as in a limits file),
    then by the TOML file at ``path`` if one is given (its connection tables are
    :mod:`pivotctl.robots.connections`')."""
    if path is None:
        return cell_limits(scene, defaults)
    tables = read_toml(Path(path), "robot limits file", LimitsError)
    overrides = dict(defaults or {})
    for key, value in tables.items():
        if key in TABLES:
            continue
        both = isinstance(value, dict) and isinstance(overrides.get(key), dict)
        overrides[key] = overrides[key] | value if both else value
    return cell_limits(scene, overrides, str(path))


def egm_limits(path: str | Path | None, scene: Scene, defaults: dict[str, Any] | None = None) -> RobotLimits:
    """The limits of an EGM robot: :func:`load_limits` at EGM's 250 Hz unless the file at ``path`` sets the
    period, which must be a multiple of EGM's 4 ms (:class:`~pivotctl.robots.connections.ConnectionsError`)."""
    limits = load_limits(path, scene, (defaults or {}) | {"period": EGM_PERIOD})
    check_egm_period(limits.period, str(path) if path else "the robot limits")
    return limits


def policy_limits(path: str | Path | None, scene: Scene, contract: dict[str, Any] | None, egm: bool = False,
                  source: str = "the policy's contract") -> RobotLimits:
    """The limits to stream a policy's setpoints within: the robot's, tightened where the policy was trained tighter.

    The robot's limits are the file's at ``path``, else the built-in ones (:func:`load_limits`; with ``egm``,
    :func:`egm_limits`). ``contract`` is the smoothing the policy was trained through (tables as in a limits
    file, or None): a value tighter than the robot's (a lower rate, a narrower range) is used, so the robot
    streams as the policy was trained; a looser one is :class:`LimitsError` naming it, since a policy's file
    must never raise what the robot may do. The period is not a limit: the file's, else EGM's 4 ms for
    ``egm``, else the contract's (a mock robot runs at the cycle the policy was trained at).
    """
    trained = None if contract is None else cell_limits(scene, contract, source)
    if egm:
        robot = egm_limits(path, scene)
    else:
        robot = load_limits(path, scene, None if trained is None else {"period": trained.period})
    if trained is None:
        return robot
    where = str(path) if path else "the built-in limits"
    joints = {}
    for name, ours in robot.joints.items():
        theirs, values = trained.joints[name], dataclasses.asdict(ours)
        for key, limit in values.items():
            claimed = getattr(theirs, key)
            looser = claimed < limit if key == "lower" else claimed > limit
            if looser and not math.isclose(claimed, limit, rel_tol=_SAME, abs_tol=_SAME):
                raise LimitsError(f"{source} claims {name}.{key} = {claimed:g} {_unit(name, key)}, looser than the "
                                  f"robot's {limit:g} ({where}); a policy may only tighten the robot's limits")
            if not looser:
                values[key] = claimed
        joints[name] = JointLimits(**values)
    return dataclasses.replace(robot, joints=joints)


_SAME = 1e-9
"""Relative difference below which a contract's value is the robot's own (a run file's JSON round trip)."""


def _unit(joint: str, key: str) -> str:
    """The unit of ``joint``'s limit ``key``."""
    order = {"max_velocity": 1, "max_acceleration": 2, "max_jerk": 3}.get(key, 0)
    return UNITS[joint] + (f"/s^{order}" if order > 1 else "/s" if order else "")


def _check_period(period: float, scene: Scene, source: str) -> None:
    """The cycle must be a whole number of physics steps, and no longer than the control step."""
    physics, control = scene.sim.physics_dt, scene.sim.control_dt
    ratio = period / physics
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        raise LimitsError(f"period {period} s in {source} must be a whole multiple of the physics step {physics} s")
    if period > control * (1 + 1e-9):
        raise LimitsError(f"period {period} s in {source} must be at most the control step {control} s")


def cycles_in_step(step: int, period: float, control_dt: float) -> int:
    """The driver cycles of control step ``step`` (0-based): the policy acts on the first cycle that starts
    at or after each multiple of ``control_dt``. That is ``control_dt / period`` cycles every step when it
    is whole (5 at 500 Hz and 10 ms), else its floor and ceiling in turn (ABB EGM's 4 ms: 3, 2, 3, 2, ...).
    Training through the smoother and deploy both step this way, so a policy sees the same stream."""
    cycle, step_us = round(period * 1e6), round(control_dt * 1e6)  # whole microseconds: exact arithmetic
    return -(-(step + 1) * step_us // cycle) + (-step * step_us // cycle)
