"""What several test modules share: one real local Ray cluster for the whole session, started on demand, free
loopback ports for an emulated ABB cell, and the guard that the suite writes only inside its temporary folders.

The guard snapshots the repository's tree and $HOME's top level before collection and compares them when the
session ends: anything added, removed or changed fails the session (exit status 1, each path named). Ray's
session folders, the libraries' folders under $HOME and Hypothesis's database, which their tools put in /tmp/ray,
$HOME and the working directory, are pointed into the session's temporary folder, and pytest's own cache is
off (pyproject's addopts).
"""

from __future__ import annotations

import dataclasses
import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import configuration

REPO = Path(__file__).resolve().parents[1]
Snapshot = dict[str, tuple[int, int] | None]
"""A watched path (``repo/...`` or ``~/...``) -> a file's size and mtime in ns, or None for a folder."""


@dataclasses.dataclass(frozen=True)
class WriteGuard:
    """The places no test may write: the repository's tree, less what Python and git write themselves
    (``unwatched`` folder names), and the top level of ``home`` (a tool's dot-folder or a stray file there)."""

    repo: Path = REPO
    home: Path = dataclasses.field(default_factory=Path.home)
    unwatched: frozenset[str] = frozenset({".git", ".venv", "__pycache__"})

    def snapshot(self) -> Snapshot:
        """Every watched path now. A folder counts by being there (its mtime moves when Python adds a
        ``__pycache__`` to it); a file by its size and mtime."""
        found: Snapshot = {}
        for folder, subfolders, files in os.walk(self.repo):
            subfolders[:] = [name for name in subfolders if name not in self.unwatched]
            where = Path(folder).relative_to(self.repo)
            for name in subfolders:
                found[f"repo/{(where / name).as_posix()}"] = None
            for name in files:
                found[f"repo/{(where / name).as_posix()}"] = _stat(Path(folder) / name)
        for entry in self.home.iterdir():
            found[f"~/{entry.name}"] = None if entry.is_dir() else _stat(entry)
        return found

    @staticmethod
    def changes(before: Snapshot, after: Snapshot) -> list[str]:
        """Each path added, removed or changed between two snapshots, one line each, sorted."""
        lines = [f"added {path}" for path in after.keys() - before.keys()]
        lines += [f"removed {path}" for path in before.keys() - after.keys()]
        lines += [f"changed {path}" for path in before.keys() & after.keys() if before[path] != after[path]]
        return sorted(lines, key=lambda line: line.split(" ", 1)[1])


def _stat(path: Path) -> tuple[int, int]:
    """A file's size and mtime in ns (a link's own, not its target's)."""
    status = path.lstat()
    return status.st_size, status.st_mtime_ns


XDG_FOLDERS = ("XDG_CACHE_HOME", "XDG_CONFIG_HOME", "XDG_DATA_HOME")
"""Where libraries keep their state under $HOME (matplotlib's font cache, onnxruntime's device id, rerun's
analytics): in the session's temporary folder while tests run."""
GUARD = pytest.StashKey[tuple[WriteGuard, Snapshot]]()
UNDO = pytest.StashKey[pytest.MonkeyPatch]()


@pytest.hookimpl(trylast=True)  # after pytest's tmp_path plugin has made its factory
def pytest_configure(config: pytest.Config) -> None:
    """Before collection (test modules import matplotlib, which fixes its folders at once): the guard's first
    snapshot; Ray's session folders (RAY_TMPDIR), the libraries' folders (:data:`XDG_FOLDERS`), both inherited
    by the commands tests run, and Hypothesis's database, in the session's temporary folder."""
    guard = WriteGuard()
    config.stash[GUARD] = guard, guard.snapshot()
    factory: pytest.TempPathFactory = config._tmp_path_factory  # the one behind the tmp_path_factory fixture
    config.stash[UNDO] = patch = pytest.MonkeyPatch()
    patch.setenv("RAY_TMPDIR", str(factory.mktemp("r")))  # short: Ray's socket paths have at most 107 bytes
    for name in XDG_FOLDERS:
        patch.setenv(name, str(factory.mktemp(name.lower())))
    configuration.set_hypothesis_home_dir(factory.mktemp("hypothesis"))


def pytest_sessionfinish(session: pytest.Session) -> None:
    """Fail the session if any test wrote outside its temporary folder, naming each path."""
    guard, before = session.config.stash[GUARD]
    found = guard.changes(before, guard.snapshot())
    if found:
        reporter = session.config.pluginmanager.get_plugin("terminalreporter")
        reporter.write("\n")  # after the progress line
        reporter.section("tests wrote outside their temporary folders", red=True, bold=True)
        for line in found:
            reporter.write_line(line)
        reporter.write_line("(a file edited by hand while the suite ran shows here too)")
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_unconfigure(config: pytest.Config) -> None:
    """The environment and Hypothesis's folder as they were."""
    config.stash[UNDO].undo()
    configuration.set_hypothesis_home_dir(None)


@pytest.fixture(scope="session")
def write_guard(pytestconfig: pytest.Config) -> WriteGuard:
    """The session's guard (see the module's docstring)."""
    return pytestconfig.stash[GUARD][0]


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


FLOOD = """
import socket, sys, time
port, seconds, count = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
    sock.bind(("127.0.0.1", 0))
    print("ready", flush=True)
    sys.stdin.readline()
    sent, end = 0, time.monotonic() + seconds
    while sent < count and time.monotonic() < end:
        for _ in range(500):
            try:
                sock.sendto(b"\\x08\\x01" * 20, ("127.0.0.1", port))
            except OSError:
                pass
        sent += 500
print(sent, flush=True)
"""


class SustainedFlood:
    """One socket in a process of its own (so that it holds no lock of this one's) that, once :meth:`start` is
    called, sends 40-byte datagrams to ``port`` on 127.0.0.1 as fast as it can, for ``seconds`` or ``count``
    datagrams, whichever ends first."""

    def __init__(self, port: int, seconds: float = 3.0, count: int = 1_500_000) -> None:
        self.process = subprocess.Popen([sys.executable, "-c", FLOOD, str(port), str(seconds), str(count)],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self.process.stdout.readline().strip() == "ready"

    def start(self) -> None:
        self.process.stdin.write("go\n")
        self.process.stdin.flush()

    def running(self) -> bool:
        return self.process.poll() is None

    def sent(self) -> int:
        """The datagrams sent, once the flood has ended."""
        stdout, _ = self.process.communicate(timeout=30)
        return int(stdout)

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait(10)


@pytest.fixture
def sustained_flood() -> type[SustainedFlood]:
    """What floods a port on 127.0.0.1 from a process of its own (the test closes it)."""
    return SustainedFlood
