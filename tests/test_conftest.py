"""The suite's guard against writes outside the temporary folders (tests/conftest.py): it sees a file added,
changed or removed anywhere in the repository's tree and a new entry at $HOME's top level, and nothing that
Python or git write themselves."""

import dataclasses
import os
from pathlib import Path

from hypothesis import configuration


def guard_of(write_guard, tmp_path: Path):
    """The session's guard, watching a made-up repository and $HOME in ``tmp_path`` instead."""
    repo, home = tmp_path / "repo", tmp_path / "home"
    for folder in (repo / "examples" / "policy", repo / "tests", home / ".config"):
        folder.mkdir(parents=True)
    (repo / "examples" / "policy" / "run.json").write_text("{}")
    (repo / "README.md").write_text("# r\n")
    (home / ".bashrc").write_text("")
    return dataclasses.replace(write_guard, repo=repo, home=home)


def test_a_file_added_changed_or_removed_in_the_repository_is_named(write_guard, tmp_path):
    guard = guard_of(write_guard, tmp_path)
    before = guard.snapshot()
    assert guard.changes(before, guard.snapshot()) == []
    (guard.repo / "examples" / "policy" / "export").mkdir()
    (guard.repo / "examples" / "policy" / "export" / "policy.onnx").write_bytes(b"x")
    (guard.repo / "error_vs_target.png").write_bytes(b"png")
    (guard.repo / "README.md").write_text("# R\n")  # same size: its mtime tells
    os.utime(guard.repo / "README.md", ns=(0, 0))
    (guard.repo / "examples" / "policy" / "run.json").unlink()
    assert guard.changes(before, guard.snapshot()) == [
        "changed repo/README.md",
        "added repo/error_vs_target.png",
        "added repo/examples/policy/export",
        "added repo/examples/policy/export/policy.onnx",
        "removed repo/examples/policy/run.json",
    ]


def test_a_new_entry_at_the_top_of_home_is_named_and_what_python_and_git_write_is_not(write_guard, tmp_path):
    guard = guard_of(write_guard, tmp_path)
    before = guard.snapshot()
    for unwatched in (guard.repo / "tests" / "__pycache__", guard.repo / ".git", guard.repo / ".venv"):
        unwatched.mkdir()
        (unwatched / "x.pyc").write_bytes(b"")
    (guard.home / ".config" / "deeper").write_text("")  # below the top level: not watched
    (guard.home / ".ray").mkdir()
    (guard.home / ".bashrc").write_text("export X=1\n")
    assert guard.changes(before, guard.snapshot()) == ["changed ~/.bashrc", "added ~/.ray"]


def test_the_session_guard_watches_this_repository_and_home_and_tools_keep_their_state_in_tmp(write_guard,
                                                                                                tmp_path_factory):
    assert write_guard.repo == Path(__file__).resolve().parents[1] and write_guard.home == Path.home()
    base = tmp_path_factory.getbasetemp()
    for name in ("RAY_TMPDIR", "XDG_CACHE_HOME", "XDG_CONFIG_HOME", "XDG_DATA_HOME"):
        assert Path(os.environ[name]).is_relative_to(base), name
    assert configuration.storage_directory("examples").path.is_relative_to(base)
