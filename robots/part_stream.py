"""The part's angle over the network: one small UDP datagram per reading, the stand-in for a camera or
tactile node, and the :class:`PartSensor` that receives them.

A reading is 33 bytes, big-endian (``struct`` format ``!4sIdddB``):

    ======  =======  ===========================================================
    bytes   type     field
    ======  =======  ===========================================================
    0-3     4 chars  ``PVA1``, the format's name and version
    4-7     uint32   sequence number, +1 per reading, wrapping at 2**32
    8-15    float64  the sender's time stamp of the reading, s
    16-23   float64  the part's angle relative to the gripper, deg
    24-31   float64  its rate, deg/s
    32      uint8    1 while the part is held, 0 once it has dropped
    ======  =======  ===========================================================

The receiver keeps the newest reading. A datagram whose sequence number is not ahead of the newest
(allowing for the wrap) arrived out of order or twice, and a reading older than ``max_age`` seconds
(by the receiver's clock, from its arrival) is stale: both are faults, since the angle the policy
would see is no longer the part's. A reading lost on the way is not: the next one replaces it.

A read never waits: it takes what has arrived (at most :data:`MAX_READS` datagrams, so that a flood
cannot hold the cycle up) and judges the newest reading's age. Waiting for the first reading is
:meth:`UdpPartSensor.wait`'s, before the run streams (the ABB cell's connect calls it).
"""

from __future__ import annotations

import math
import struct
import time
from dataclasses import dataclass

from pivotctl.robots.connections import LOCALHOST, PART_PORT
from pivotctl.robots.driver import DriverFault
from pivotctl.robots.sensor import PartReading, PartSensor
from pivotctl.robots.udp import MAX_READS, SEQUENCE_MOD, is_ahead, listen

MAGIC = b"PVA1"
FORMAT = struct.Struct("!4sIdddB")


class PartStreamError(DriverFault):
    """A part-angle datagram that is malformed, or a stream that went stale."""


@dataclass(frozen=True)
class PartMessage:
    """One reading as sent: sequence number, the sender's time stamp (s), and the part."""

    sequence: int
    stamp: float
    angle: float
    velocity: float
    held: bool


def encode(message: PartMessage) -> bytes:
    """The datagram of ``message``."""
    return FORMAT.pack(MAGIC, message.sequence % SEQUENCE_MOD, message.stamp, message.angle, message.velocity,
                       int(message.held))


def decode(data: bytes) -> PartMessage:
    """A datagram's reading, or :class:`PartStreamError` saying why it is not one."""
    if len(data) != FORMAT.size:
        raise PartStreamError(f"a part-angle datagram of {len(data)} bytes (the format has {FORMAT.size})")
    magic, sequence, stamp, angle, velocity, held = FORMAT.unpack(data)
    if magic != MAGIC:
        raise PartStreamError(f"a datagram that is not a part-angle reading: it starts {magic!r}, not {MAGIC!r}")
    if not all(math.isfinite(v) for v in (stamp, angle, velocity)) or held not in (0, 1):
        raise PartStreamError(f"a part-angle reading with a value out of range: stamp {stamp}, angle {angle}, "
                              f"rate {velocity}, held {held}")
    return PartMessage(sequence, stamp, angle, velocity, bool(held))


class UdpPartSensor(PartSensor):
    """Receives part-angle datagrams on ``host:port`` and reads the newest in order.

    :param max_age: how old the newest reading may be when read, s; older is a fault (the sender stopped).
    """

    def __init__(self, host: str = LOCALHOST, port: int = PART_PORT, max_age: float = 0.05) -> None:
        self.max_age = max_age
        self._socket = listen(host, port, PartStreamError, "part readings")
        self._socket.setblocking(False)
        self._newest: PartMessage | None = None
        self._arrived = 0.0

    @property
    def address(self) -> tuple[str, int]:
        """Where this sensor listens (the port bound, if 0 was asked for)."""
        return self._socket.getsockname()

    def read(self) -> PartReading:
        """The newest reading, without waiting; :class:`PartStreamError` if none has come, none is younger than
        ``max_age``, or one came out of order."""
        self._drain()
        if self._newest is None:
            raise PartStreamError(f"no part-angle reading received yet on {self.address[0]}:{self.address[1]}")
        age = time.monotonic() - self._arrived
        if age > self.max_age:
            raise PartStreamError(f"the part-angle stream is stale: the newest reading arrived {age * 1000:.0f} ms "
                                  f"ago (at most {self.max_age * 1000:.0f} ms)")
        return PartReading(angle=self._newest.angle, velocity=self._newest.velocity, held=self._newest.held)

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` seconds for a first reading; whether one came."""
        deadline = time.monotonic() + timeout
        while self._newest is None and time.monotonic() < deadline:
            self._drain()
            time.sleep(0.001)
        return self._newest is not None

    def _drain(self) -> None:
        """Take the datagrams waiting (at most :data:`MAX_READS`), keeping the newest."""
        for _ in range(MAX_READS):
            try:
                data = self._socket.recv(FORMAT.size + 1)
            except BlockingIOError:
                return
            message = decode(data)
            if self._newest is not None and not is_ahead(message.sequence, self._newest.sequence):
                raise PartStreamError(f"part-angle readings out of order: sequence {message.sequence} came after "
                                      f"{self._newest.sequence}")
            self._newest, self._arrived = message, time.monotonic()

    def close(self) -> None:
        """Stop listening."""
        self._socket.close()
