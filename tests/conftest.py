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
