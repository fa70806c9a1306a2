"""Where a real cell's parts are on the network, and how the arm's axes map: the robot file's
``[egm]``, ``[gripper]`` and ``[part_sensor]`` tables (``examples/robot-egm.toml`` spells them out).

Every key is optional; the defaults are those of ``pivotctl emulate egm``, so that the emulator and
``pivotctl deploy --driver egm`` find each other on 127.0.0.1 with no robot file at all. The gripper's
default port is 5020 rather than Modbus's 502, which only root may bind; a real gripper (or its
Modbus gateway) serves 502, which its robot file then says.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from annotated_types import Interval, Len
from pydantic import AfterValidator

from pivotctl.errors import InputError
from pivotctl.tables import TABLE, read_toml, validated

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


def _ipv4(text: str) -> str:
    try:
        return str(ipaddress.IPv4Address(text))
    except ValueError:
        raise ValueError("must be an IPv4 address such as \"192.168.125.100\"") from None


Host = Annotated[str, AfterValidator(_ipv4)]
Port = Annotated[int, Interval(ge=1, le=65535)]
Axis = Annotated[int, Interval(ge=1, le=MAX_AXES)]
DeviceId = Annotated[int, Interval(ge=0, le=247)]
"""Modbus's device (slave) ids."""
Byte = Annotated[int, Interval(ge=0, le=255)]
"""Modbus's speed and force register bytes."""
Angle = Annotated[float, Interval(ge=-360.0, le=360.0)]
"""deg; a whole number is taken too, as every number below."""
Sign = Annotated[float, Interval(ge=-1.0, le=1.0)]
Tolerance = Annotated[float, Interval(ge=0.01, le=10.0)]
Silence = Annotated[float, Interval(ge=8.0, le=1000.0)]
"""ms: two EGM cycles to a second."""
ConnectTimeout = Annotated[float, Interval(ge=0.1, le=60.0)]
"""s: a minute's wait at most."""
RequestTimeout = Annotated[float, Interval(ge=10.0, le=5000.0)]
ReadingAge = Annotated[float, Interval(ge=1.0, le=1000.0)]
Pose = Annotated[tuple[Angle, ...], Len(1, MAX_AXES)]


@dataclass(frozen=True)
class EgmSettings:
    """The PC's EGM endpoint and the axis that is joint R (``axis angle = sign * R + offset``)."""

    __pydantic_config__ = TABLE

    host: Host = LOCALHOST
    """The PC's address the controller sends to (the UC device's remote address); deploy listens there."""
    port: Port = EGM_PORT
    """The PC's UDP port (the UC device's remote port)."""
    axis: Axis = 6
    """The robot axis that is joint R, 1-based as ABB numbers them."""
    sign: Sign = 1.0
    offset_deg: Angle = 0.0
    pose_deg: Pose | None = None
    """Every axis of the pose the robot pivots in, deg; the axes other than R are held there. Deploy refuses
    to stream unless the robot is within ``pose_tolerance_deg`` of it (None: hold wherever the robot is)."""
    pose_tolerance_deg: Tolerance = 1.0
    silence_ms: Silence = 100.0
    """How long the controller may stay silent before deploy stops with a fault."""
    connect_timeout_s: ConnectTimeout = 5.0
    """How long deploy waits for the controller's first message."""


@dataclass(frozen=True)
class GripperSettings:
    """The gripper's Modbus TCP server, and the speed and force of every request (0-255)."""

    __pydantic_config__ = TABLE

    host: Host = LOCALHOST
    port: Port = GRIPPER_PORT
    device_id: DeviceId = DEVICE_ID
    speed: Byte = 255
    force: Byte = 255
    timeout_ms: RequestTimeout = 500.0
    """How long one Modbus request may take before the gripper counts as unreachable."""


@dataclass(frozen=True)
class PartSensorSettings:
    """Where deploy receives the part-angle datagrams (``robots.part_stream``)."""

    __pydantic_config__ = TABLE

    host: Host = LOCALHOST
    port: Port = PART_PORT
    max_age_ms: ReadingAge = 50.0
    """The oldest a reading may be when the policy reads it."""


@dataclass(frozen=True)
class Connections:
    """The three connections of a real cell."""

    __pydantic_config__ = TABLE | {"extra": "ignore"}  # the robot file's other keys are its limits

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


def connections_from(tables: dict[str, Any], source: str = "robot file") -> Connections:
    """The connections in a robot file's tables (other keys are the limits', ignored here), validated
    (:func:`pivotctl.tables.validated`: each value against its field's type and range)."""
    found = validated(Connections, tables, source, ConnectionsError)
    egm = found.egm
    if egm.sign not in (1.0, -1.0):
        raise ConnectionsError(f"egm.sign in {source} must be 1 or -1, got {egm.sign:g}")
    if egm.pose_deg is not None and not egm.axis <= len(egm.pose_deg):
        raise ConnectionsError(f"egm.pose_deg in {source} has {len(egm.pose_deg)} axes; egm.axis {egm.axis} is not one")
    return found


def load_connections(path: str | Path | None) -> Connections:
    """The connections of the robot file at ``path``, or the defaults without one."""
    if path is None:
        return Connections()
    return connections_from(read_toml(Path(path), "robot file", ConnectionsError), str(path))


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
