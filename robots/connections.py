"""Where a real cell's parts are on the network, and how the arm's axes map: the robot file's
``[egm]``, ``[gripper]`` and ``[part_sensor]`` tables (``examples/robot-egm.toml`` spells them out).

Every key is optional; the defaults are those of ``pivotctl emulate egm``, so that the emulator and
``pivotctl deploy --driver egm`` find each other on 127.0.0.1 with no robot file at all. The gripper's
default port is 5020 rather than Modbus's 502, which only root may bind; a real gripper (or its
Modbus gateway) serves 502, which its robot file then says.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import math
import reprlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pivotctl.errors import InputError

LOCALHOST = "127.0.0.1"
EGM_PORT = 6510
"""The PC port an EGM controller is usually configured to send to."""
GRIPPER_PORT = 5020
"""The emulated gripper's port: Modbus TCP's own, 502, which a real gripper (or its gateway) serves, only
root may bind."""
PART_PORT = 6520
"""The PC port the part-angle stream goes to."""
DEVICE_ID = 9
"""Robotiq's default Modbus device (slave) id."""
EGM_PERIOD = 0.004
"""EGM's cycle, s: 250 Hz, the fastest the controller runs it (its sample rate is a multiple of 4 ms)."""
TABLES = ("egm", "gripper", "part_sensor")
"""The robot file's tables read here (the limits are its other keys)."""
MAX_AXES = 12
"""Most joints in an EGM message's joint list: six or seven robot axes (external axes travel in a list of
their own)."""
DEFAULT_POSE = (0.0, 0.0, 0.0, 0.0, 90.0, 0.0)
"""The emulated robot's axes (deg) when the robot file names no pose: axis 5 at 90 deg turns the wrist
down, and axis 6 (joint R by default) swings the part."""


class ConnectionsError(InputError):
    """A robot file's connection table that cannot be used."""


@dataclass(frozen=True)
class EgmSettings:
    """The PC's EGM endpoint and the axis that is joint R (``axis angle = sign * R + offset``)."""

    host: str = LOCALHOST
    """The PC's address the controller sends to (the UC device's remote address); deploy listens there."""
    port: int = EGM_PORT
    """The PC's UDP port (the UC device's remote port)."""
    axis: int = 6
    """The robot axis that is joint R, 1-based as ABB numbers them."""
    sign: float = 1.0
    offset_deg: float = 0.0
    pose_deg: tuple[float, ...] | None = None
    """Every axis of the pose the robot pivots in, deg; the axes other than R are held there. Deploy refuses
    to stream unless the robot is within ``pose_tolerance_deg`` of it (None: hold wherever the robot is)."""
    pose_tolerance_deg: float = 1.0
    silence_ms: float = 100.0
    """How long the controller may stay silent before deploy stops with a fault."""
    connect_timeout_s: float = 5.0
    """How long deploy waits for the controller's first message."""


@dataclass(frozen=True)
class GripperSettings:
    """The gripper's Modbus TCP server, and the speed and force of every request (0-255)."""

    host: str = LOCALHOST
    port: int = GRIPPER_PORT
    device_id: int = DEVICE_ID
    speed: int = 255
    force: int = 255
    timeout_ms: float = 500.0
    """How long one Modbus request may take before the gripper counts as unreachable."""


@dataclass(frozen=True)
class PartSensorSettings:
    """Where deploy receives the part-angle datagrams (``robots.part_stream``)."""

    host: str = LOCALHOST
    port: int = PART_PORT
    max_age_ms: float = 50.0
    """The oldest a reading may be when the policy reads it."""


@dataclass(frozen=True)
class Connections:
    """The three connections of a real cell."""

    egm: EgmSettings = EgmSettings()
    gripper: GripperSettings = GripperSettings()
    part_sensor: PartSensorSettings = PartSensorSettings()

    def pose(self) -> tuple[float, ...]:
        """The pivoting pose's axes, deg: the robot file's, else :data:`DEFAULT_POSE` with R's axis at R = 0."""
        if self.egm.pose_deg is not None:
            return self.egm.pose_deg
        pose = list(DEFAULT_POSE) + [0.0] * max(0, self.egm.axis - len(DEFAULT_POSE))
        pose[self.egm.axis - 1] = self.egm.offset_deg
        return tuple(pose)

    def addresses(self) -> dict[str, str]:
        """Each connection's host:port, for messages."""
        return {name: f"{getattr(self, name).host}:{getattr(self, name).port}" for name in TABLES}


_RANGES: dict[str, tuple[float, float]] = {
    "port": (1, 65535), "axis": (1, MAX_AXES), "offset_deg": (-360.0, 360.0), "pose_tolerance_deg": (0.01, 10.0),
    "silence_ms": (8.0, 1000.0), "connect_timeout_s": (0.1, 60.0), "device_id": (0, 247), "speed": (0, 255),
    "force": (0, 255), "timeout_ms": (10.0, 5000.0), "max_age_ms": (1.0, 1000.0),
}
"""The range of each number: two EGM cycles to a second of silence, a minute's wait at most to connect,
Modbus's device ids and register bytes."""


def connections_from(tables: dict[str, Any], source: str = "robot file") -> Connections:
    """The connections in a robot file's tables (other keys are the limits', ignored here), validated."""
    found = {}
    for name, kind in (("egm", EgmSettings), ("gripper", GripperSettings), ("part_sensor", PartSensorSettings)):
        table = tables.get(name, {})
        if not isinstance(table, dict):
            raise ConnectionsError(f"[{name}] in {source} must be a table")
        fields = {f.name: f for f in dataclasses.fields(kind)}
        values = {}
        for key, value in table.items():
            if key not in fields:
                raise ConnectionsError(f"unknown key {name}.{key} in {source} (known: {', '.join(fields)})")
            values[key] = _value(value, fields[key].default, f"{name}.{key}", source)
        found[name] = kind(**values)
    egm = found["egm"]
    if egm.sign not in (1.0, -1.0):
        raise ConnectionsError(f"egm.sign in {source} must be 1 or -1, got {egm.sign:g}")
    if egm.pose_deg is not None and not egm.axis <= len(egm.pose_deg):
        raise ConnectionsError(f"egm.pose_deg in {source} has {len(egm.pose_deg)} axes; egm.axis {egm.axis} is not one")
    return Connections(**found)


def load_connections(path: str | Path | None) -> Connections:
    """The connections of the robot file at ``path``, or the defaults without one."""
    if path is None:
        return Connections()
    from pivotctl.scene import read_toml

    return connections_from(read_toml(Path(path), "robot file", ConnectionsError), str(path))


def _value(value: Any, default: Any, key: str, source: str) -> Any:
    """``value`` checked as the kind of value ``key`` takes (that of its default) and within its range."""
    name = key.split(".")[1]
    if name == "host":
        try:
            return str(ipaddress.IPv4Address(value if isinstance(value, str) else ""))
        except ValueError:
            raise ConnectionsError(f"{key} in {source} must be an IPv4 address such as \"192.168.125.100\", got "
                                   f"{reprlib.repr(value)}") from None
    if name == "pose_deg":
        if not (isinstance(value, list) and 1 <= len(value) <= MAX_AXES):
            raise ConnectionsError(f"{key} in {source} must be a list of 1 to {MAX_AXES} angles, deg")
        return tuple(_number(v, False, key, source, (-360.0, 360.0)) for v in value)
    if name == "sign":
        return _number(value, False, key, source, (-1.0, 1.0))
    return _number(value, isinstance(default, int), key, source, _RANGES[name])


def _number(value: Any, integer: bool, key: str, source: str, bounds: tuple[float, float]) -> float | int:
    is_number = isinstance(value, int if integer else (int, float)) and not isinstance(value, bool)
    if not is_number or (isinstance(value, float) and not math.isfinite(value)):
        kind = "a whole number" if integer else "a finite number"
        raise ConnectionsError(f"{key} in {source} must be {kind}, got {reprlib.repr(value)}")
    low, high = bounds
    if not low <= value <= high:
        raise ConnectionsError(f"{key} in {source} must be between {low:g} and {high:g}, got {reprlib.repr(value)}")
    return value if integer else float(value)


def check_egm_period(period: float, source: str = "the robot limits") -> None:
    """EGM's cycle is a whole multiple of 4 ms; :class:`ConnectionsError` if ``period`` is not."""
    if abs(period / EGM_PERIOD - round(period / EGM_PERIOD)) > 1e-6 or period < EGM_PERIOD * (1 - 1e-9):
        raise ConnectionsError(f"EGM's cycle is a multiple of 4 ms; period in {source} is {period:g} s")


def check_timing(connections: Connections, period: float, source: str = "the robot file") -> None:
    """The controller's silence and the part readings' age may each span a lost message or two at the
    cycle ``period``: at least 2.5 cycles, or one lost datagram would stop the run."""
    shortest = 2.5 * period * 1000
    for key, value in (("egm.silence_ms", connections.egm.silence_ms),
                       ("part_sensor.max_age_ms", connections.part_sensor.max_age_ms)):
        if value < shortest:
            raise ConnectionsError(f"{key} in {source} must be at least 2.5 cycles ({shortest:g} ms at the "
                                   f"{period * 1000:g} ms cycle), got {value:g}")
