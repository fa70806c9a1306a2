"""No command destroys or overwrites data it did not write, and a full disk leaves no partial file.

Each case runs the command for real against a folder that holds the user's own files, and checks the
exit code, the one-line message, and that every file that was there is still there byte for byte with
nothing added. A full disk is a lowered RLIMIT_FSIZE in a child process with SIGXFSZ ignored: a write
past the limit fails with EFBIG, as one on a full disk fails with ENOSPC, and needs no privilege.
"""

import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pivotctl import runs
from pivotctl.cli import app

runner = CliRunner()
EXAMPLES = Path(__file__).parents[2] / "examples"
PAPER = EXAMPLES / "policy-position-part1"
SCRIPTED_EVAL = ("eval", "--controller", "scripted", "--targets", "-20,20", "--runs", "1", "--json")


def tree(root: Path) -> dict[str, bytes | None]:
    """Every file and folder under ``root`` (hidden ones too), a file with its bytes."""
    return {str(p.relative_to(root)): None if p.is_dir() else p.read_bytes() for p in sorted(root.rglob("*"))}


def the_error(stderr: str) -> str:
    """The one ``pivotctl:`` line of ``stderr``, asserted to be its last line and its only one, without a traceback."""
    lines = [line for line in stderr.splitlines() if line.strip()]
    said = [line for line in lines if line.startswith("pivotctl:")]
    assert len(said) == 1 and lines[-1] == said[0] and "Traceback" not in stderr, stderr
    return said[0]


def pivotctl(*args: str, file_size: int | None = None, cwd: Path | None = None,
             timeout: float = 300) -> subprocess.CompletedProcess:
    """``python -m pivotctl ARGS`` in a child process, its files capped at ``file_size`` bytes (a full disk)."""
    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG, not a kill
        resource.setrlimit(resource.RLIMIT_FSIZE, (file_size, file_size))

    return subprocess.run([sys.executable, "-m", "pivotctl", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=timeout, preexec_fn=None if file_size is None else limit)


@pytest.fixture
def run(tmp_path):
    """A copy of the paper-faithful example run, with a file of the user's own beside its files."""
    folder = Path(shutil.copytree(PAPER, tmp_path / "run", ignore=shutil.ignore_patterns("export")))
    (folder / "mine.txt").write_text("the user's own notes")
    return folder


# 1. export --out --force replaces only an export, never the run, the working directory or what holds them.

@pytest.mark.parametrize(("where", "message"), [
    (lambda run: run, "holds the policy it would export"),
    (lambda run: run.parent, "holds the policy it would export"),
    (lambda run: run / "notes", "lies inside the run folder"),
    (lambda run: run.parent / "area" / "work", "is the working directory or holds it"),
    (lambda run: run.parent / "area", "is the working directory or holds it"),
])
def test_export_refuses_an_out_that_is_the_run_inside_it_or_the_working_directory(run, where, message, monkeypatch):
    work = run.parent / "area" / "work"
    work.mkdir(parents=True)
    (work / "draft.txt").write_text("work in progress")
    (run / "notes").mkdir()
    (run / "notes" / "n.txt").write_text("notes")
    monkeypatch.chdir(work)
    before = tree(run.parent)
    result = runner.invoke(app, ["export", str(run), "--out", str(where(run)), "--force"])
    assert result.exit_code == 2 and message in the_error(result.stderr)
    assert tree(run.parent) == before


def test_export_refuses_the_working_directory_given_as_dot(run, monkeypatch):
    work = run.parent / "work"
    work.mkdir()
    (work / "draft.txt").write_text("work in progress")
    monkeypatch.chdir(work)
    before = tree(run.parent)
    result = runner.invoke(app, ["export", str(run), "--out", ".", "--force"])
    assert result.exit_code == 2 and "is the working directory or holds it" in the_error(result.stderr)
    assert tree(run.parent) == before


def test_export_force_replaces_only_a_folder_that_holds_an_export_and_nothing_else(run, tmp_path):
    out = tmp_path / "exported"
    shutil.copytree(PAPER / "export", out)
    (out / "README.txt").write_text("mine")
    before = tree(tmp_path)
    result = runner.invoke(app, ["export", str(run), "--out", str(out), "--force"])
    assert result.exit_code == 2 and "holds files export does not write (README.txt)" in the_error(result.stderr)
    assert tree(tmp_path) == before


def test_export_force_swaps_in_a_new_export_and_a_full_disk_keeps_the_old_one_whole(run, tmp_path):
    out = tmp_path / "exported"
    shutil.copytree(PAPER / "export", out)
    before = tree(tmp_path)
    full = pivotctl("export", str(run), "--out", str(out), "--force", file_size=16_000)  # policy.onnx is 30 KB
    assert full.returncode == 2 and the_error(full.stderr).startswith(f"pivotctl: error: cannot write {out}: File too large")
    assert tree(tmp_path) == before  # the old export whole, no staging folder left
    result = pivotctl("export", str(run), "--out", str(out), "--force")
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in out.iterdir()) == ["NOTE.md", "policy.json", "policy.onnx"]
    assert (out / "policy.json").read_bytes() != before["exported/policy.json"]  # the new export, not the old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exported", "run"]  # nothing left beside it
    assert tree(run) == {k.removeprefix("run/"): v for k, v in before.items() if k.startswith("run/")}


# 2. train removes only what it wrote, and never writes over a file of a name it writes.

def test_train_refuses_a_folder_that_holds_a_file_of_a_name_training_writes(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / runs.EVALUATIONS).write_text("step,success_rate\n1,0.5\n")
    (out / "notes.txt").write_text("mine")
    before = tree(tmp_path)
    result = runner.invoke(app, ["train", "--preset", "smoke", "--out", str(out)])
    assert result.exit_code == 2
    assert f"{out} holds evaluations.csv, which training writes, but no run" in the_error(result.stderr)
    assert tree(tmp_path) == before  # nor a lock file left


@pytest.mark.parametrize("command", [("train", "--preset", "smoke"), SCRIPTED_EVAL])
def test_a_lock_file_that_is_not_pivotctls_is_refused_not_written_over(tmp_path, command):
    out = tmp_path / "mine"
    out.mkdir()
    (out / runs.LOCK).write_text("held by my own tool\n")
    before = tree(tmp_path)
    result = runner.invoke(app, [*command, "--out", str(out)])
    assert result.exit_code == 2
    assert f"{out / runs.LOCK} is not a pivotctl lock (it holds 'held by my own tool')" in the_error(result.stderr)
    assert tree(tmp_path) == before


def test_train_interrupted_before_it_learns_removes_only_what_it_wrote(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    (out / "data").mkdir()
    (out / "data" / "cell.toml").write_text("[arm]\n")
    before = tree(tmp_path)
    proc = subprocess.Popen([sys.executable, "-m", "pivotctl", "train", "--steps", "4096", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # Python's own handler
    deadline = time.time() + 60
    while not (out / runs.RUN_FILE).exists() and not (out / runs.LOCK).exists() and time.time() < deadline:
        time.sleep(0.1)  # locked: the simulator loads, then the 180 demonstrations of the default preset begin
    time.sleep(3.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode in (130, -signal.SIGINT), err  # see test_train's test of SIGINT during demonstrations
    assert the_error(err) == f"pivotctl: interrupted before training began; nothing was kept ({out} holds no run)"
    assert tree(tmp_path) == before


@pytest.mark.parametrize("existing", [True, False])
def test_train_on_a_full_disk_fails_in_one_line_and_removes_what_it_wrote(tmp_path, existing):
    out = tmp_path / "mine" / "run"
    if existing:
        out.mkdir(parents=True)
        (out / "notes.txt").write_text("mine")
    before = tree(tmp_path)
    result = pivotctl("train", "--preset", "smoke", "--eval-every", "100000", "--out", str(out), file_size=20_000)
    assert result.returncode == 2
    assert the_error(result.stderr) == f"pivotctl: error: cannot write to {out}: File too large; nothing was kept"
    assert tree(tmp_path) == before  # no run file, no lock, no folder it made


def test_train_on_a_full_disk_after_a_checkpoint_keeps_a_run_that_resumes(tmp_path):
    out = tmp_path / "run"
    result = pivotctl("train", "--preset", "smoke", "--eval-every", "100000", "--out", str(out), file_size=200_000)
    assert result.returncode == 2 and the_error(result.stderr).endswith(
        f"File too large; --resume {out} continues from its last checkpoint")
    assert runs.latest_checkpoint(out) is not None and not list(out.rglob("*.tmp*"))
    assert not [p for p in out.rglob("*.rrd")]  # the recording that failed is not there in part
    assert (out / runs.LOCK).read_text() == ""  # released


# 3. eval --out: one writer at a time, and --force replaces only eval's own results.

def test_a_second_eval_into_the_same_out_is_refused_while_the_first_writes(tmp_path):
    out = tmp_path / "ev"
    first = subprocess.Popen([sys.executable, "-m", "pivotctl", *SCRIPTED_EVAL, "--targets", "-40:40:1", "--seed", "1",
                              "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not ((out / runs.LOCK).is_file() and (out / runs.LOCK).read_text().strip()) and time.time() < deadline:
        time.sleep(0.05)
    second = runner.invoke(app, [*SCRIPTED_EVAL, "--out", str(out), "--force"])
    assert second.exit_code == 2
    assert f"{out} is in use: process {first.pid} is writing to it" in the_error(second.stderr)
    _, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    assert '"seed": 1' in (out / "results.json").read_text()  # the first one's results, whole
    assert sorted(p.name for p in out.iterdir()) == ["error_vs_target.png", "results.csv", "results.json"]


def test_eval_force_refuses_a_folder_with_results_and_files_of_the_users_own(tmp_path):
    out = tmp_path / "ev"
    assert runner.invoke(app, [*SCRIPTED_EVAL, "--out", str(out)]).exit_code == 0
    (out / "notes.txt").write_text("mine")
    before = tree(tmp_path)
    result = runner.invoke(app, [*SCRIPTED_EVAL, "--seed", "1", "--out", str(out), "--force"])
    assert result.exit_code == 2 and "holds files eval does not write (notes.txt)" in the_error(result.stderr)
    assert tree(tmp_path) == before


@pytest.mark.parametrize("existing", [True, False])
def test_eval_on_a_full_disk_fails_in_one_line_and_leaves_the_folder_as_it_was(tmp_path, existing):
    out = tmp_path / "ev"
    if existing:  # results of an earlier eval, replaced with --force
        assert runner.invoke(app, [*SCRIPTED_EVAL, "--out", str(out)]).exit_code == 0
    before = tree(tmp_path)
    result = pivotctl(*SCRIPTED_EVAL, "--seed", "1", "--out", str(out), "--force", file_size=4_000)
    assert result.returncode == 2
    assert the_error(result.stderr) == f"pivotctl: error: cannot write to {out}: File too large"
    assert tree(tmp_path) == before  # no partial results.json or results.csv, no lock


# 4. --record: a full disk or a file that is not a regular one is refused in one line, and no file is left.

@pytest.mark.parametrize("command", [("rollout", "--target", "20"),
                                     ("deploy", str(PAPER / "export"), "--target", "20", "--duration", "1")])
def test_a_recording_on_a_full_disk_fails_in_one_line_within_seconds_and_leaves_no_file(tmp_path, command):
    (tmp_path / "older.rrd").write_bytes(b"an older recording")
    before = tree(tmp_path)
    start = time.monotonic()
    result = pivotctl(*command, "--record", str(tmp_path / "new.rrd"), file_size=20_000, timeout=120)
    assert result.returncode == 2 and time.monotonic() - start < 60
    said = the_error(result.stderr)
    assert said == f"pivotctl: error: cannot write the recording {tmp_path / 'new.rrd'}: File too large"
    assert tree(tmp_path) == before


def test_eval_keeps_recordings_of_the_same_cells_unless_forced(tmp_path):
    record = tmp_path / "rec"
    record.mkdir()
    (record / "mujoco-part1-target20.rrd").write_bytes(b"an earlier sweep's recording")
    (record / "notes.txt").write_text("mine")
    before = tree(tmp_path)
    result = runner.invoke(app, [*SCRIPTED_EVAL, "--record", str(record)])
    assert result.exit_code == 2
    assert "already holds mujoco-part1-target20.rrd of the recordings this sweep writes" in the_error(result.stderr)
    assert tree(tmp_path) == before
    full = pivotctl(*SCRIPTED_EVAL, "--record", str(record), "--force", file_size=20_000)
    assert full.returncode == 2 and the_error(full.stderr).startswith("pivotctl: error: cannot write the recording ")
    assert tree(tmp_path) == before  # the older recording whole, no partial one beside it
    assert runner.invoke(app, [*SCRIPTED_EVAL, "--record", str(record), "--force"]).exit_code == 0
    assert sorted(p.name for p in record.iterdir()) == ["mujoco-part1-target-20.rrd", "mujoco-part1-target20.rrd",
                                                        "notes.txt"]
    assert (record / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize("command", [("rollout",), ("deploy", str(PAPER / "export"), "--target", "20")])
def test_a_record_path_that_is_not_a_regular_file_is_refused(tmp_path, command):
    (tmp_path / "full.rrd").symlink_to("/dev/full")  # a device that fails every write with ENOSPC
    result = runner.invoke(app, [*command, "--record", str(tmp_path / "full.rrd")])
    assert result.exit_code == 2
    assert the_error(result.stderr) == f"pivotctl: error: --record {tmp_path / 'full.rrd'} is not a regular file"
    assert [p.name for p in tmp_path.iterdir()] == ["full.rrd"] and (tmp_path / "full.rrd").is_symlink()
