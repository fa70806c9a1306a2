"""What the UDP streams of a cell share: a socket bound where it is told, and sequence numbers that wrap."""

from __future__ import annotations

import socket

SEQUENCE_MOD = 2**32
"""Sequence numbers are uint32: they wrap to 0."""
MAX_READS = 64
"""Most datagrams one read takes from a socket (the EGM endpoint once it has the controller's message, the
part sensor each read): a flood costs a bounded share of the cycle, and the rest waits in the socket."""


def listen(host: str, port: int, error: type[Exception], what: str) -> socket.socket:
    """A UDP socket bound to ``host:port`` (0: a free port), or ``error`` saying it cannot listen for ``what``."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise error(f"cannot listen for {what} on {host}:{port}: {exc.strerror or exc}") from None
    return sock


def is_ahead(sequence: int, newest: int) -> bool:
    """Whether ``sequence`` comes after ``newest``, allowing for the wrap (serial-number arithmetic)."""
    return 0 < (sequence - newest) % SEQUENCE_MOD < SEQUENCE_MOD // 2
