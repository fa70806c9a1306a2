"""Ray, as pivotctl uses it: a session per command, and a map of independent jobs as Ray tasks.

A Ray that pivotctl starts itself runs on this machine only: every process listens on 127.0.0.1,
there is no dashboard, and no usage statistics are sent. To use several machines, start a cluster
with ``ray start`` and give its address (``--address HOST:PORT``); pivotctl then only connects.
A task whose worker dies (its process killed, its node lost) is run again, up to
:data:`TASK_RETRIES` times.
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

from pivotctl.errors import InputError

T = TypeVar("T")
R = TypeVar("R")

LOCALHOST = "127.0.0.1"
TASK_RETRIES = 3
"""Runs of a task beyond the first when its worker dies (Ray's own retry of system failures)."""
LOCAL_ENV = {
    "RAY_USAGE_STATS_ENABLED": "0",  # no usage statistics
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",  # Ray's switch for a single-machine Ray: it listens on loopback only
}
"""Environment of a Ray that pivotctl starts (its processes inherit it)."""
OBJECT_STORE_BYTES = 256 * 2**20
"""Object store of a Ray that pivotctl starts: its tasks pass cells, configs and small results only."""


class ClusterError(InputError):
    """Ray could not be started, or not reached at the address given: refused in one line like other bad input."""


def is_connected() -> bool:
    """Whether this process is already connected to a Ray (say, a test session's cluster)."""
    if "ray" not in sys.modules:
        return False
    import ray

    return ray.is_initialized()


def start(num_cpus: int | None = None, address: str | None = None) -> None:
    """Connect to the Ray at ``address``, or start a local one with ``num_cpus`` CPUs (all by default)."""
    os.environ.update(LOCAL_ENV if address is None else {"RAY_USAGE_STATS_ENABLED": "0"})
    import ray

    if address is not None:
        _check_reachable(address)
    options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    try:
        if address is None:
            ray.init(num_cpus=num_cpus, _node_ip_address=LOCALHOST, object_store_memory=OBJECT_STORE_BYTES, **options)
        else:
            ray.init(address=address, **options)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"the Ray at {address}" if address else "a local Ray"
        raise ClusterError(f"cannot start or reach {where}: {' '.join(str(exc).split())}") from None


def _check_reachable(address: str, timeout: float = 5.0) -> None:
    """Refuse an ``address`` that is not HOST:PORT or where nothing listens (Ray itself would retry for minutes)."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise ClusterError(f"cannot reach the Ray at {address}: give the head node as HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        raise ClusterError(f"cannot reach the Ray at {address}: {exc.strerror or exc}") from None


def stop() -> None:
    """Disconnect from Ray, and stop it if this process started it."""
    import ray

    ray.shutdown()


@contextlib.contextmanager
def session(address: str | None = None) -> Iterator[None]:
    """Ray for one command: connected to ``address``, or a local Ray started for it and stopped after.
    A process already connected (a test's cluster) keeps its connection.

    Meanwhile stdout goes to stderr: Ray prints what its nodes report (a worker lost, say) to stdout,
    which is the command's own, for its table or its one JSON object.
    """
    with contextlib.redirect_stdout(sys.stderr):
        if is_connected():
            yield
            return
        start(address=address)
        try:
            yield
        finally:
            stop()


def run_all(function: Callable[[T], R], items: Sequence[T],
            on_result: Callable[[int, R], None] | None = None) -> list[R]:
    """``function`` on each of ``items`` as Ray tasks of one CPU each; results in the order of ``items``.

    ``on_result(i, result)`` is called here as each task finishes. A task whose worker died is run
    again (:data:`TASK_RETRIES`); an error raised by ``function`` itself is raised here, the other
    tasks cancelled.
    """
    import ray

    task = ray.remote(num_cpus=1, max_retries=TASK_RETRIES, retry_exceptions=False)(function)
    index = {task.remote(item): i for i, item in enumerate(items)}
    pending, results = list(index), {}
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                i = index[ref]
                results[i] = ray.get(ref)
                if on_result is not None:
                    on_result(i, results[i])
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    return [results[i] for i in range(len(items))]
