"""What several test modules share: one real local Ray cluster for the whole session, started on demand."""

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
