"""pivotctl.runs: the run folder's lock, atomic writes, normalization statistics as JSON, the logs, clearing."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

from pivotctl import caps, runs
from pivotctl.runs import RunError, RunLock


def _lock_holder(run_dir, release: bool) -> subprocess.Popen:
    """A process that takes the lock of ``run_dir``, says so, then waits for stdin to close; with
    ``release`` it releases the lock in order, else it dies holding it (as a killed run would)."""
    code = textwrap.dedent(f"""
        import os, sys
        from pivotctl.runs import RunLock
        lock = RunLock({str(run_dir)!r}).__enter__()
        print("locked", flush=True)
        sys.stdin.read()
        if {release}:
            lock.__exit__(None, None, None)
        os._exit(0)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_a_second_writer_is_refused_naming_the_process_that_holds_the_lock(tmp_path):
    holder = _lock_holder(tmp_path, release=True)
    try:
        with pytest.raises(RunError, match=rf"in use: process {holder.pid} is writing to it"), RunLock(tmp_path):
            pass
    finally:
        holder.communicate("")
    with RunLock(tmp_path) as lock:  # released in order: free, and nothing to take over
        assert lock.took_over is None
        assert (tmp_path / runs.LOCK).read_text().strip() == str(os.getpid())
    assert (tmp_path / runs.LOCK).read_text() == ""


def test_the_lock_of_a_process_that_died_holding_it_is_taken_over(tmp_path):
    holder = _lock_holder(tmp_path, release=False)
    holder.communicate("")
    assert (tmp_path / runs.LOCK).read_text().strip() == str(holder.pid)  # the dead process's PID is still there
    with RunLock(tmp_path) as lock:
        assert lock.took_over == holder.pid


def test_an_atomic_write_shows_the_old_file_or_the_new_one_never_part(tmp_path):
    path = tmp_path / "file.json"
    path.write_text("old")

    def write_half_then_fail(tmp):
        tmp.write_text("ne")
        assert path.read_text() == "old"  # while writing, the final name still holds the old file
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        runs.atomic_write(path, write_half_then_fail)
    assert path.read_text() == "old" and sorted(tmp_path.iterdir()) == [path]  # and no temporary file is left
    runs.atomic_write(path, lambda tmp: tmp.write_text("new"))
    assert path.read_text() == "new" and sorted(tmp_path.iterdir()) == [path]


STATS = {"gamma": 0.99, "epsilon": 1e-8, "clip_reward": 10.0, "ret_mean": -80.5, "ret_var": 1.2e5, "ret_count": 2048.0}


def test_normalization_statistics_round_trip_through_json(tmp_path):
    path = tmp_path / "stats.json"
    runs.write_normalization(path, STATS)
    assert json.loads(path.read_text())["format"] == runs.NORMALIZATION_FORMAT
    assert runs.read_normalization(path) == STATS


@pytest.mark.parametrize("change", [
    {"ret_var": -1.0}, {"ret_count": 0.0}, {"gamma": 1.5}, {"epsilon": True}, {"ret_mean": "NaN"},
    {"clip_reward": None}, {"format": "pickle"},
])
def test_normalization_statistics_out_of_range_or_of_the_wrong_type_are_refused(tmp_path, change):
    path = tmp_path / "stats.json"
    path.write_text(json.dumps({"format": runs.NORMALIZATION_FORMAT} | STATS | change))
    with pytest.raises(RunError):
        runs.read_normalization(path)


@pytest.mark.parametrize("text", ["", "{", "[1, 2]", json.dumps({"format": runs.NORMALIZATION_FORMAT, "gamma": 0.9})])
def test_a_truncated_or_incomplete_statistics_file_is_refused(tmp_path, text):
    path = tmp_path / "stats.json"
    path.write_text(text)
    with pytest.raises(RunError):
        runs.read_normalization(path)


def test_the_writability_check_creates_nothing(tmp_path):
    runs.check_writable(tmp_path / "a" / "b")
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "file").write_text("")
    with pytest.raises(RunError, match="cannot write to"):
        runs.check_writable(tmp_path / "file" / "run")


def test_clearing_a_run_folder_removes_what_training_wrote_and_keeps_the_rest(tmp_path):
    for name in (runs.RUN_FILE, runs.EPISODES, runs.BEST, "policy.tmp.zip", runs.LOCK, "notes.txt", "notes.tmp"):
        (tmp_path / name).write_text("x")
    for name in (runs.TENSORBOARD, runs.CHECKPOINTS):
        (tmp_path / name / "sub").mkdir(parents=True)
    runs.clear(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [runs.LOCK, "notes.tmp", "notes.txt"]


def test_statistics_that_are_not_a_regular_file_are_refused_at_once(tmp_path):
    fifo, zero = tmp_path / "fifo.json", tmp_path / "zero.json"
    os.mkfifo(fifo)
    zero.symlink_to("/dev/zero")
    for path in (fifo, zero):
        with pytest.raises(RunError, match="is not a regular file"):
            runs.read_normalization(path)


def test_a_run_file_past_its_cap_is_refused_before_it_is_parsed(tmp_path):
    (tmp_path / runs.RUN_FILE).write_text('{"format": "pivotctl-run/1"' + " " * caps.RUN_FILE_BYTES_MAX + "}")
    with pytest.raises(RunError, match="is larger than 1 MiB"):
        runs.read_run_file(tmp_path)


def test_a_log_is_cut_back_to_a_step_and_keeps_its_header(tmp_path):
    log = tmp_path / runs.EPISODES
    log.write_text("step,return\n100,-1.5\n200,-1.0\n300,nan\n")
    runs.truncate_log(log, 200)
    assert log.read_text().splitlines() == ["step,return", "100,-1.5", "200,-1.0"]


@pytest.mark.parametrize(("text", "message"), [
    ("step,return\n1.5,2\n", "step '1.5', not a whole number"), ("step,return\n-1,2\n", "step '-1'"),
    ("step,return\n" + "9" * 5000 + ",2\n", "not a whole number"), ("step,return\n1,lots\n", "return 'lots', not a number"),
    ("return,step\n1,2\n", "first column is 'return', not 'step'"), ("step,return\n1\n", "has 1 fields"),
    ("step,return\n1,\x002\n", "NUL byte"),
])
def test_a_log_that_is_not_one_is_refused_before_the_run_is_touched(tmp_path, text, message):
    (tmp_path / runs.EPISODES).write_text(text)
    with pytest.raises(RunError, match=message):
        runs.check_logs(tmp_path)
    assert (tmp_path / runs.EPISODES).read_text() == text
