"""What several test modules share: one real local Ray cluster for the whole session, started on demand, and
free loopback ports for an emulated ABB cell."""

import socket
from collections.abc import Iterator

import pytest


@pytest.fixture(scope="session")
def ray_cluster() -> Iterator[None]:
    """A local Ray of two CPUs on 127.0.0.1 (no dashboard, no usage statistics), this process connected to it.

    pivotctl's commands run in this process find it connected and use it rather than starting their own.
    """
    from pivotctl import cluster

    cluster.start(num_cpus=2)
    yield
    cluster.stop()


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture
def cell_ports() -> dict[str, dict[str, int]]:
    """A robot file's connection tables on free 127.0.0.1 ports: EGM and the part stream (UDP), the gripper (TCP)."""
    return {"egm": {"port": _free_port(socket.SOCK_DGRAM)}, "gripper": {"port": _free_port(socket.SOCK_STREAM)},
            "part_sensor": {"port": _free_port(socket.SOCK_DGRAM)}}
