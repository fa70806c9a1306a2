"""No command destroys or overwrites data it did not write, and a full disk leaves no partial file.

Each case runs the command for real against a folder that holds the user's own files, and checks the
exit code, the one-line message, and that every file that was there is still there byte for byte with
nothing added. A full disk is a lowered RLIMIT_FSIZE in a child process with SIGXFSZ ignored: a write
past the limit fails with EFBIG, as one on a full disk fails with ENOSPC, and needs no privilege.
"""

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pivotctl import export as pivotctl_export
from pivotctl import folders, runs
from pivotctl import policy as pivotctl_policy
from pivotctl.cli import app
from pivotctl.policy import load_policy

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


@pytest.mark.slow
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


EXPORT = PAPER / "export"
OTHER = EXAMPLES / "policy-deploy"  # a second run, whose export differs from the paper's


def exported_bytes(folder: Path = EXPORT) -> dict[str, bytes]:
    return {name: (folder / name).read_bytes() for name in ("NOTE.md", "policy.json", "policy.onnx")}


@pytest.mark.parametrize("held", [
    {"NOTE.md": b"mine\n"},
    {"policy.json": b'{"my": "settings"}'},
    {"policy.json": b'{"format": "pivotctl-policy/1"}', "NOTE.md": b"mine\n"},  # not all of an export's files
    {**exported_bytes(), "policy.json": b'{"format": "my-tool/2", "contract": {}}'},
    {**exported_bytes(), "policy.json": b"not json"},
    {**exported_bytes(), "policy.json": b"[1, 2]"},
], ids=["lone-note", "lone-contract", "two-of-three", "other-format", "not-json", "not-an-object"])
def test_export_force_refuses_a_folder_that_is_not_exactly_an_export(run, tmp_path, held):
    out = tmp_path / "notes"
    out.mkdir()
    for name, data in held.items():
        (out / name).write_bytes(data)
    before = tree(tmp_path)
    result = runner.invoke(app, ["export", str(run), "--out", str(out), "--force"])
    assert result.exit_code == 2
    assert "--force replaces only an exported folder" in the_error(result.stderr)
    assert tree(tmp_path) == before  # byte for byte, nothing added (no staging folder, no lock)


@pytest.mark.slow
def test_two_exports_to_the_same_new_out_at_once_one_succeeds_the_other_is_refused(tmp_path):
    out = tmp_path / "X"
    sources = [str(PAPER), str(OTHER)]
    procs = [subprocess.Popen([sys.executable, "-m", "pivotctl", "export", source, "--out", str(out)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for source in sources]
    done = [(source, *proc.communicate(timeout=300), proc.returncode) for source, proc in zip(sources, procs, strict=True)]
    won = [source for source, _, _, code in done if code == 0]
    assert len(won) == 1, done
    (_, _, err, code), = [d for d in done if d[0] not in won]
    assert code == 2 and the_error(err).startswith("pivotctl: error: "), err
    assert sorted(p.name for p in out.iterdir()) == ["NOTE.md", "policy.json", "policy.onnx"]
    exported = load_policy(out)  # whole: its digests match and onnxruntime runs it
    assert json.loads((out / "policy.json").read_text())["source"]["file"].startswith(won[0])
    assert exported.form == "onnx"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["X"]  # no staging folder, no lock left


@pytest.mark.slow
def test_an_out_that_appears_while_exporting_is_not_written_over(run, tmp_path, monkeypatch):
    """Both exports passed the check of --out while it was free; the second to finish is refused."""
    out = tmp_path / "X"
    load = pivotctl_policy.open_policy

    def other_export_first(found):
        other = pivotctl("export", str(OTHER), "--out", str(out))
        assert other.returncode == 0, other.stderr
        return load(found)

    monkeypatch.setattr(pivotctl_policy, "open_policy", other_export_first)
    result = runner.invoke(app, ["export", str(run), "--out", str(out)])
    assert result.exit_code == 2
    assert the_error(result.stderr) == (f"pivotctl: error: {out} appeared while the new one was being written; it "
                                        "was not touched, nothing was moved there")
    record = json.loads((out / "policy.json").read_text())
    assert record["source"]["file"] == str(OTHER / "policy.zip")  # the other export, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["X", "run"]


@pytest.mark.parametrize("force", [False, True])
@pytest.mark.slow
def test_a_second_export_is_refused_while_one_writes_the_same_out(run, tmp_path, monkeypatch, force):
    out = tmp_path / "X"
    if force:
        shutil.copytree(EXPORT, out)
    write, seen = pivotctl_export._write_onnx, []

    def with_another(policy, path):
        seen.append(pivotctl("export", str(OTHER), "--out", str(out), *(["--force"] if force else [])))
        write(policy, path)

    monkeypatch.setattr(pivotctl_export, "_write_onnx", with_another)
    result = runner.invoke(app, ["export", str(run), "--out", str(out), *(["--force"] if force else [])])
    assert result.exit_code == 0, result.output
    (other,) = seen
    assert other.returncode == 2
    said = the_error(other.stderr)
    assert f"--out {out} is being written by another export" in said and f"process {os.getpid()}" in said
    assert json.loads((out / "policy.json").read_text())["source"]["file"] == str(run / "policy.zip")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["X", "run"]


@pytest.mark.parametrize("added", ["mine.txt", "policy.json"])
@pytest.mark.slow
def test_a_file_added_to_the_export_while_force_replaces_it_is_kept(run, tmp_path, monkeypatch, added):
    out = tmp_path / "X"
    shutil.copytree(EXPORT, out)
    write = pivotctl_export._write_onnx

    def and_a_users_file(policy, path):
        write(policy, path)
        (out / added).write_text('{"mine": true}')  # a file of the user's own, or their own contract over it

    monkeypatch.setattr(pivotctl_export, "_write_onnx", and_a_users_file)
    result = runner.invoke(app, ["export", str(run), "--out", str(out), "--force"])
    assert result.exit_code == 2
    said = the_error(result.stderr)
    assert said.startswith(f"pivotctl: error: {out} changed while the export was being written: it now ")
    assert said.endswith("it was put back as it was, nothing exported")
    assert (out / added).read_text() == '{"mine": true}'
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.name != added} == {
        name: data for name, data in exported_bytes().items() if name != added}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["X", "run"]  # nothing hidden beside it


def test_a_file_added_to_the_replaced_folder_after_its_check_is_kept_and_said(tmp_path):
    """The instant between the check of the folder moved aside and its removal: what lands there is kept."""
    out, staging = tmp_path / "X", tmp_path / ".X.new"
    out.mkdir()
    (out / "a").write_text("old")
    staging.mkdir()
    (staging / "a").write_text("new")

    def checked_then_added(aside):
        (aside / "late.txt").write_text("mine")
        return None

    with pytest.raises(folders.Changed, match="files were added to the folder it replaced") as caught:
        folders.swap_in(staging, out, checked_then_added, old=["a"])
    kept = Path(str(caught.value).rsplit("kept in ", 1)[1])
    assert (out / "a").read_text() == "new" and (kept / "late.txt").read_text() == "mine"
    assert sorted(p.name for p in kept.iterdir()) == ["late.txt"]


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


@pytest.mark.slow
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
@pytest.mark.slow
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


@pytest.mark.slow
def test_train_on_a_full_disk_after_a_checkpoint_keeps_a_run_that_resumes(tmp_path):
    out = tmp_path / "run"
    result = pivotctl("train", "--preset", "smoke", "--eval-every", "100000", "--out", str(out), file_size=200_000)
    assert result.returncode == 2 and the_error(result.stderr).endswith(
        f"File too large; --resume {out} continues from its last checkpoint")
    assert runs.latest_checkpoint(out) is not None and not list(out.rglob("*.tmp*"))
    assert not [p for p in out.rglob("*.rrd")]  # the recording that failed is not there in part
    assert (out / runs.LOCK).read_text() == ""  # released


# 3. eval --out: one writer at a time, and --force replaces only eval's own results.

@pytest.mark.slow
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
@pytest.mark.slow
def test_eval_on_a_full_disk_fails_in_one_line_and_leaves_the_folder_as_it_was(tmp_path, existing):
    out = tmp_path / "ev"
    if existing:  # results of an earlier eval, replaced with --force
        assert runner.invoke(app, [*SCRIPTED_EVAL, "--out", str(out)]).exit_code == 0
    before = tree(tmp_path)
    shown = SCRIPTED_EVAL[:-1]  # without --json: the progress bar runs, and leaves no line before the error
    result = pivotctl(*shown, "--seed", "1", "--out", str(out), "--force", file_size=4_000)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [f"pivotctl: error: cannot write to {out}: File too large"]
    assert tree(tmp_path) == before  # no partial results.json or results.csv, no lock


# 4. --record: a full disk or a file that is not a regular one is refused in one line, and no file is left.

@pytest.mark.parametrize("command", [("rollout", "--target", "20"),
                                     ("deploy", str(PAPER / "export"), "--target", "20", "--duration", "1")])
@pytest.mark.slow
def test_a_recording_on_a_full_disk_fails_in_one_line_within_seconds_and_leaves_no_file(tmp_path, command):
    (tmp_path / "older.rrd").write_bytes(b"an older recording")
    before = tree(tmp_path)
    start = time.monotonic()
    result = pivotctl(*command, "--record", str(tmp_path / "new.rrd"), file_size=20_000, timeout=120)
    assert result.returncode == 2 and time.monotonic() - start < 60
    said = the_error(result.stderr)
    unwritten = f"pivotctl: error: cannot write the recording {tmp_path / 'new.rrd'}: File too large"
    assert said == unwritten if command[0] == "rollout" else said.startswith(f"{unwritten}; the run ended ")
    assert tree(tmp_path) == before


@pytest.mark.slow
def test_a_deploy_whose_recording_cannot_be_written_still_reports_its_run(tmp_path):
    """The run's own end (its outcome, a fault while it ran) is not hidden by the file that failed after it."""
    result = pivotctl("deploy", str(PAPER / "export"), "--target", "20", "--duration", "1", "--json",
                      "--record", str(tmp_path / "new.rrd"), file_size=20_000, timeout=120)
    report = json.loads(result.stdout)
    assert result.returncode == 2 and report["outcome"] in ("success", "timeout", "dropped")
    assert report["recording_error"] == f"cannot write the recording {tmp_path / 'new.rrd'}: File too large"
    assert the_error(result.stderr).endswith(f"; the run ended {report['outcome']}")
    assert not (tmp_path / "new.rrd").exists()


@pytest.mark.slow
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


def test_a_file_of_the_users_own_with_a_temporary_name_is_never_written_over(tmp_path):
    """Files are written beside their place first; where the name chosen for that is taken, another is."""
    (tmp_path / "new.tmp.rrd").write_text("mine")
    result = runner.invoke(app, ["rollout", "--target", "20", "--record", str(tmp_path / "new.rrd")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "new.tmp.rrd").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new.rrd", "new.tmp.rrd"]
