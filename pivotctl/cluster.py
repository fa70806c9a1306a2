"""Ray, as pivotctl uses it: a session per command, and a map of independent jobs as Ray tasks.

A Ray that pivotctl starts itself runs on this machine only: every process listens on 127.0.0.1,
there is no dashboard, no usage statistics are sent, and its token (Ray's authentication) lives in
the environment of its processes rather than in a file under $HOME. To use several machines, start
a cluster with ``ray start`` and give its address (``--address HOST:PORT``); pivotctl then only
connects. An address is first asked for a gRPC server's handshake, which a Ray head gives at once
(what is not a Ray head is refused within :data:`CONNECT_TIMEOUT_S` seconds, rather than after Ray's
own minutes of retries), and Ray's connection to it is bounded as well (:data:`CONNECT_ENV`). The
handshake is plain HTTP/2: a head that serves TLS (``RAY_USE_TLS``) is refused.

Ray turns 127.0.0.1 into this machine's network address, on the head and on the driver, unless
told otherwise: pivotctl tells it (:data:`PINNED_ENV`, and the driver's node address), and before
any task runs it checks what Ray reports: its head at the address given, and for 127.0.0.1 every
node, this process's too, at 127.0.0.1 (:func:`check_placement`). A Ray that reports otherwise is
disconnected and refused.

A task whose worker dies (its process killed, its node lost) is run again, up to
:data:`TASK_RETRIES` times.
"""

from __future__ import annotations

import contextlib
import dataclasses
import ipaddress
import os
import secrets
import socket
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

from pivotctl.errors import InputError

T = TypeVar("T")
R = TypeVar("R")

LOCALHOST = "127.0.0.1"
LOOPBACK_NAMES = {LOCALHOST, "localhost"}
"""Host names that mean this machine: the Ray there is kept on 127.0.0.1."""
TASK_RETRIES = 3
"""Runs of a task beyond the first when its worker dies (Ray's own retry of system failures)."""
PINNED_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
"""Ray's switch for a single-machine Ray: its node address is 127.0.0.1 rather than the network's
(Ray reads it when it is imported, so it is set before)."""
LOCAL_ENV = {"RAY_USAGE_STATS_ENABLED": "0", **PINNED_ENV}
"""Environment of a Ray that pivotctl starts (its processes inherit it), with a fresh ``RAY_AUTH_TOKEN``."""
CONNECT_TIMEOUT_S = 3
"""Seconds a head has to answer each step of a connection: the gRPC handshake, then Ray's own steps."""
CONNECT_ENV = {
    "RAY_USAGE_STATS_ENABLED": "0",
    "RAY_gcs_rpc_server_connect_timeout_s": str(CONNECT_TIMEOUT_S),  # Ray's wait for the head's gRPC channel
    "RAY_py_gcs_connect_timeout_s": str(CONNECT_TIMEOUT_S),  # ... and for its first answer (30 s by default)
    "RAY_gcs_server_port_wait_time_s": "1",  # one attempt of Ray's connection, not twenty
    "RAY_gcs_server_request_timeout_seconds": "10",  # the search for this machine's node (60 s by default)
}
"""Environment of a process that connects to a running Ray: Ray's connection bounded to seconds."""
OBJECT_STORE_BYTES = 256 * 2**20
"""Object store of a Ray that pivotctl starts: its tasks pass cells, configs and small results only."""
HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes.fromhex("000000040000000000")
"""A client's HTTP/2 connection preface (RFC 9113, 3.4) with an empty SETTINGS frame; a gRPC server, as
Ray's head is, answers with a frame header of its own SETTINGS."""
FRAME_HEADER_BYTES = 9
SETTINGS_FRAME = 0x4


class ClusterError(InputError):
    """Ray could not be started, or not reached at the address given: refused in one line like other bad input."""


@dataclasses.dataclass(frozen=True)
class Placement:
    """Where a connected Ray says it is: its head's address (the GCS), this process's node and every live node."""

    gcs_address: str
    driver_ip: str
    node_ips: tuple[str, ...]


def is_connected() -> bool:
    """Whether this process is already connected to a Ray (say, a test session's cluster)."""
    if "ray" not in sys.modules:
        return False
    import ray

    return ray.is_initialized()


def start(num_cpus: int | None = None, address: str | None = None) -> None:
    """Connect to the Ray at ``address``, or start a local one with ``num_cpus`` CPUs (all by default);
    either way checked where Ray says it is (:func:`check_placement`) before it is used."""
    host, port = (LOCALHOST, None) if address is None else check_address(address)
    os.environ.update({**LOCAL_ENV, "RAY_AUTH_TOKEN": secrets.token_hex(32)} if address is None else
                      {**CONNECT_ENV, **(PINNED_ENV if host == LOCALHOST else {})})
    import ray

    where = f"the Ray at {address}" if address else "a local Ray"
    if host == LOCALHOST and ray.util.get_node_ip_address() != LOCALHOST:
        raise ClusterError(f"cannot keep {where} on 127.0.0.1: Ray was imported before pivotctl could pin it, and "
                           f"would use {ray.util.get_node_ip_address()}")
    options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    try:
        if address is None:
            ray.init(num_cpus=num_cpus, _node_ip_address=LOCALHOST, object_store_memory=OBJECT_STORE_BYTES, **options)
        else:
            with _stderr_held():
                ray.init(address=f"{host}:{port}", _node_ip_address=LOCALHOST if host == LOCALHOST else None, **options)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise ClusterError(f"cannot start or reach {where}: {' '.join(str(exc).split())}") from None
    try:
        check_placement(host, port, placement())
    except ClusterError:
        ray.shutdown()
        raise


@contextlib.contextmanager
def _stderr_held(limit: int = 2**20) -> Iterator[None]:
    """What Ray's C++ core writes to stderr (the file descriptor, past Python) while it connects, held back:
    dropped if the connection fails, so that the refusal is the one line; written out (its first ``limit``
    bytes) once it succeeds."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        held.seek(0)
        os.write(2, held.read(limit))


def check_address(address: str) -> tuple[str, int]:
    """``address`` as the host and port to connect to (``localhost`` as 127.0.0.1), refused unless it is
    HOST:PORT and a gRPC server answers there, as a Ray head does (:func:`_check_speaks_grpc`)."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 2**16:
        raise ClusterError(f"cannot reach the Ray at {address}: give the head node as HOST:PORT")
    host = LOCALHOST if host in LOOPBACK_NAMES else host
    if host != LOCALHOST and _loopback(host):
        raise ClusterError(f"cannot reach the Ray at {address}: a Ray on this machine is reached at 127.0.0.1, the "
                           "one loopback address pivotctl pins Ray to; give 127.0.0.1:PORT")
    _check_speaks_grpc(host, int(port))
    return host, int(port)


def _loopback(host: str) -> bool:
    """Whether ``host`` (an address, or a name as this machine resolves it) is a loopback address: 127.0.0.2,
    127.1, ::1, or a name mapped to one, which Ray would not keep to loopback as it keeps 127.0.0.1."""
    try:
        found = socket.getaddrinfo(host.strip("[]"), None, proto=socket.IPPROTO_TCP)
    except (OSError, UnicodeError):
        return False  # not resolved here: the connection check says so
    return any(ipaddress.ip_address(info[4][0].split("%")[0]).is_loopback for info in found)


def _check_speaks_grpc(host: str, port: int, timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Refuse an address where nothing listens, or where what listens does not answer HTTP/2's preface
    with its SETTINGS within ``timeout`` (silent, or another protocol): Ray itself would retry for minutes."""
    where = f"cannot reach the Ray at {host}:{port}"
    deadline = time.monotonic() + timeout
    try:
        with socket.create_connection((host, port), timeout=timeout) as sock:
            sock.sendall(HTTP2_PREFACE)
            header = b""
            while len(header) < FRAME_HEADER_BYTES:
                sock.settimeout(max(deadline - time.monotonic(), 0.01))
                chunk = sock.recv(FRAME_HEADER_BYTES - len(header))
                if not chunk:
                    break
                header += chunk
    except TimeoutError:
        raise ClusterError(f"{where}: it accepted the connection but gave no gRPC answer in {timeout:g} s; "
                           "not a Ray head") from None
    except OSError as exc:
        raise ClusterError(f"{where}: {exc.strerror or exc}") from None
    if len(header) < FRAME_HEADER_BYTES or header[3] != SETTINGS_FRAME:
        raise ClusterError(f"{where}: what listens there does not speak gRPC; not a Ray head")


def placement() -> Placement:
    """Where the Ray this process is connected to says it is."""
    import ray

    return Placement(gcs_address=ray.get_runtime_context().gcs_address, driver_ip=ray.util.get_node_ip_address(),
                     node_ips=tuple(node["NodeManagerAddress"] for node in ray.nodes() if node["Alive"]))


def check_placement(host: str, port: int | None, reported: Placement) -> None:
    """Refuse a Ray whose head is not at ``host`` (and ``port``, when one was given) or, for 127.0.0.1, any of
    whose nodes, this process's own among them, Ray reports at another address."""
    head = f"{host}:{port}" if port is not None else host
    gcs_host, _, gcs_port = reported.gcs_address.rpartition(":")
    if gcs_host != host or (port is not None and gcs_port != str(port)):
        raise ClusterError(f"the Ray at {head} reports its head at {reported.gcs_address}; refused, as Ray would "
                           "run the tasks elsewhere than asked")
    if host == LOCALHOST:
        elsewhere = sorted({reported.driver_ip, *reported.node_ips} - {LOCALHOST})
        if elsewhere:
            raise ClusterError(f"the Ray at {head} reports nodes at {', '.join(elsewhere)}, not only 127.0.0.1; "
                               "refused, as its tasks would leave this machine (start the head with "
                               "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 ray start --head --node-ip-address 127.0.0.1)")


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
