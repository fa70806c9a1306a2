"""pivotctl eval: sweeps over targets x parts x backends, independent of the worker count."""

import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import matplotlib.pyplot as plt
import pytest
from typer.testing import CliRunner

from pivotctl import sweep
from pivotctl.cli import app
from pivotctl.policy import PolicyError, load_policy
from pivotctl.sweep import SweepError, parse_targets

runner = CliRunner()
EXAMPLES = Path(__file__).parents[2] / "examples"
EXAMPLE = str(EXAMPLES / "policy-position-part1")


def invoke(*args):
    return runner.invoke(app, ["eval", *args])


@pytest.mark.parametrize(("text", "targets"), [
    ("-40:40:20", [-40.0, -20.0, 0.0, 20.0, 40.0]), ("-10:10:7", [-10.0, -3.0, 4.0]), ("5", [5.0]),
    ("-20, 0,20", [-20.0, 0.0, 20.0]),
])
def test_targets_parse_as_a_range_or_a_list(text, targets):
    assert parse_targets(text) == pytest.approx(targets)


@pytest.mark.parametrize("text", ["1:2", "10:0:5", "0:10:0", "a,b", ""])
def test_bad_targets_are_refused(text):
    with pytest.raises(SweepError, match="bad --targets"):
        parse_targets(text)


@pytest.mark.slow
def test_results_do_not_depend_on_the_number_of_workers(tmp_path):
    args = ["--parts", "1,2", "--targets", "-30,10", "--runs", "2", "--seed", "7"]
    for workers in ("1", "2"):
        assert invoke(EXAMPLE, *args, "--workers", workers, "--out", str(tmp_path / workers)).exit_code == 0
    one, two = ((tmp_path / w / "results.json").read_text() for w in ("1", "2"))
    assert one == two
    report = json.loads(one)
    assert len(report["cells"]) == 4 and (tmp_path / "1" / "results.csv").read_text().count("\n") == 5


def tiny_sweep() -> list[sweep.Cell]:
    """Three one-run cells of the example policy on MuJoCo."""
    learned = load_policy(EXAMPLE)
    return sweep.cells(str(learned.path), learned.spec, ["mujoco"], ["1"], [-30, 10, 30], 1, 7)


@pytest.fixture
def worker_takes_second(monkeypatch):
    """This process takes a sweep's first cell, then waits until a spawned worker has taken one (so both run
    cells however fast the cells are and however slowly the worker starts); the indices it ran are returned."""
    take, here = sweep._take, []

    def waiting_take(taken, count):
        deadline = time.monotonic() + 120
        while here and taken.value <= len(here) and time.monotonic() < deadline:
            time.sleep(0.01)
        i = take(taken, count)
        if i is not None:
            here.append(i)
        return i

    monkeypatch.setattr(sweep, "_take", waiting_take)
    return here


@pytest.mark.slow
def test_each_finished_cell_is_reported_once_and_results_come_in_the_order_of_the_cells(worker_takes_second):
    todo = tiny_sweep()
    seen = {1: [], 2: []}
    alone = sweep.sweep(todo, workers=1, on_result=lambda i, r: seen[1].append((i, r)))
    shared = sweep.sweep(todo, workers=2, on_result=lambda i, r: seen[2].append((i, r)))
    assert shared == alone and [r.target for r in alone] == [-30, 10, 30]
    assert seen[1] == list(enumerate(alone)) and sorted(seen[2], key=lambda x: x[0]) == seen[1]
    assert 0 < len(worker_takes_second) < len(todo)  # this process and the worker each ran cells


@pytest.mark.slow
def test_a_workers_error_is_raised_in_the_caller(tmp_path, worker_takes_second):
    todo = tiny_sweep()
    todo[1] = dataclasses.replace(todo[1], policy=str(tmp_path / "missing"))  # the worker takes it
    with pytest.raises(PolicyError, match="no policy at"):
        sweep.sweep(todo, workers=2)
    assert 1 not in worker_takes_second


def test_the_scripted_baseline_across_both_simulators_reports_the_gap():
    result = invoke("--controller", "scripted", "--backend", "all", "--targets", "-10,10", "--runs", "2", "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert set(report["summary"]["per_backend"]) == {"mujoco", "pybullet"}
    rates = report["summary"]["per_backend"].values()
    assert report["summary"]["gap_pp"] == pytest.approx(100 * (max(rates) - min(rates)))
    cell = report["cells"][0]
    assert {"success_rate", "drop_rate", "error_mean", "error_std", "steps_to_success"} <= set(cell)


@pytest.mark.parametrize(("backend", "expected"), [("pybullet", ["pybullet"]), ("pybullet,mujoco", ["pybullet", "mujoco"]),
                                                   (" mujoco , pybullet ", ["mujoco", "pybullet"]),
                                                   ("all", ["mujoco", "pybullet"])])
def test_backends_are_one_name_a_comma_list_or_all(backend, expected):
    result = invoke("--controller", "scripted", "--backend", backend, "--targets", "10", "--runs", "1", "--json")
    assert result.exit_code == 0, result.output
    assert [c["backend"] for c in json.loads(result.stdout)["cells"]] == expected


@pytest.mark.slow
def test_min_success_gates_with_exit_code_1():
    passed = invoke(EXAMPLE, "--targets", "20", "--runs", "2", "--min-success", "0.5")
    failed = invoke(EXAMPLE, "--parts", "2", "--targets", "40", "--runs", "2", "--min-success", "0.5")  # trained on part 1
    assert passed.exit_code == 0
    assert failed.exit_code == 1 and "below --min-success" in failed.stderr


@pytest.mark.parametrize(("args", "message"), [
    (["missing-run"], "no policy at"),
    ([], "give a POLICY (run folder, policy .zip or exported folder)"),
    ([EXAMPLE, "--targets", "0:10:0"], "bad --targets"),
    ([EXAMPLE, "--parts", "9"], "unknown part '9'"),
    ([EXAMPLE, "--backend", "gazebo"],
     "unknown backend 'gazebo'; choose from mujoco, pybullet, several comma-separated (as mujoco,pybullet) or all"),
    ([EXAMPLE, "--backend", "mujoco,gazebo"], "unknown backend 'gazebo'; choose from mujoco, pybullet, several"),
    ([EXAMPLE, "--backend", ","], "--backend ',' names no backend; choose from"),
    ([EXAMPLE, "--backend", "all,mujoco"], "--backend all takes every backend; give it alone"),
    ([EXAMPLE, "--backend", "mujoco,mujoco"], "--backend 'mujoco,mujoco' names 'mujoco' twice"),
    ([EXAMPLE, "--targets", "-50,0"], "within +-40"),
])
def test_bad_eval_input_gets_one_line_and_exit_code_2(args, message):
    result = invoke(*args)
    assert result.exit_code == 2 and message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_a_corrupt_policy_file_is_refused(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text((Path(EXAMPLE) / "run.json").read_text())
    (run / "policy.zip").write_bytes(b"not a zip")
    result = invoke(str(run))
    assert result.exit_code == 2 and "cannot load policy" in result.stderr


def test_a_setup_that_breaks_the_policy_contract_is_refused_in_one_line(tmp_path):
    slow = tmp_path / "slow.toml"
    slow.write_text("[sim]\ncontrol_dt = 0.02\n")
    for args, message in ((["--actuator", "torque"], "actuator: trained 'position', requested 'torque'"),
                          (["--scene", str(slow)], "control_dt: trained 0.01, requested 0.02"),
                          (["--observation", "paper", "--ignore-contract"], "cannot be ignored")):
        result = invoke(EXAMPLE, "--targets", "10", "--runs", "1", *args)
        assert result.exit_code == 2 and message in result.stderr, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1


def test_ignore_contract_goes_on_with_a_warning():
    result = invoke(EXAMPLE, "--targets", "10", "--runs", "1", "--actuator", "torque", "--ignore-contract", "--json")
    assert result.exit_code == 0, result.stderr
    assert "warning: contract differs" in result.stderr and json.loads(result.stdout)["cells"][0]["runs"] == 1


def test_eval_results_plot_as_error_against_target(tmp_path):
    assert invoke(EXAMPLE, "--parts", "1,2", "--targets", "-20,20", "--runs", "1", "--out", str(tmp_path / "a")).exit_code == 0
    assert (tmp_path / "a" / "error_vs_target.png").stat().st_size > 10_000
    out = tmp_path / "fig3.png"
    result = runner.invoke(app, ["plot", str(tmp_path / "a"), str(tmp_path / "a"), "--label", "x", "--label", "y",
                                 "--part", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 10_000
    rows = tmp_path / "fig4_compared.png"
    result = runner.invoke(app, ["plot", str(tmp_path / "a"), str(tmp_path / "a"), "--label", "x", "--label", "y",
                                 "--part", "all", "--out", str(rows)])
    assert result.exit_code == 0, result.output
    assert plt.imread(rows).shape[0] == 2 * plt.imread(tmp_path / "a" / "error_vs_target.png").shape[0]  # a row each


@pytest.mark.parametrize(("make", "message"), [
    (lambda d: (d / "results.json").write_text("{"), "not a readable eval result"),
    (lambda d: (d / "results.json").write_text('{"cells": [{"target": 1}]}'), "not a readable eval result"),
    (lambda d: (d / "results.json").write_text("[]"), "not a readable eval result: it is not a table of cells"),
    (lambda d: (d / "results.json").write_text("{}"), "not a readable eval result: it is not a table of cells"),
    (lambda d: (d / "results.json").write_text('{"cells": []}'), "covers part '1'"),
])
@pytest.mark.parametrize("part", ["1", "all"])
def test_unreadable_eval_results_are_refused_by_plot(tmp_path, make, message, part):
    make(tmp_path)
    message = "has no cells" if part == "all" and "covers" in message else message
    result = runner.invoke(app, ["plot", str(tmp_path), "--part", part, "--out", str(tmp_path / "f.png")])
    assert result.exit_code == 2 and message in result.stderr


def test_plot_refuses_runs_mixed_with_eval_results(tmp_path):
    (tmp_path / "results.json").write_text('{"cells": []}')
    result = runner.invoke(app, ["plot", str(tmp_path), EXAMPLE])
    assert result.exit_code == 2 and "not both" in result.stderr


HEAVY_ON_LOW_FRICTION = "[contact]\nsliding = 0.64\n" + "".join(
    f"[parts.{name}]\nmass = {mass}\n" for name, mass in (("1", 1.07), ("2", 0.49), ("3", 1.65)))
"""The catalog's parts 1.3x heavier, on 0.75x the friction."""


def test_the_scripted_controller_can_believe_another_cell_and_the_report_says_which(tmp_path):
    (tmp_path / "real.toml").write_text(HEAVY_ON_LOW_FRICTION)
    (tmp_path / "nominal.toml").write_text("")
    args = ["--controller", "scripted", "--scene", str(tmp_path / "real.toml"), "--parts", "3",
            "--targets", "-29,21,35", "--runs", "2", "--smoothing", "ruckig", "--json"]
    oracle = json.loads(invoke(*args).stdout)
    believing = json.loads(invoke(*args, "--controller-scene", str(tmp_path / "nominal.toml")).stdout)
    assert oracle["controller_scene"].startswith("oracle") and believing["controller_scene"].endswith("nominal.toml")
    assert oracle["summary"]["success_rate"] == 1.0 > believing["summary"]["success_rate"] + 0.5


def test_a_believed_cell_without_the_swept_part_is_refused(tmp_path):
    (tmp_path / "believed.toml").write_text("")
    result = invoke("--controller", "scripted", "--parts", "4", "--scene", str(EXAMPLES / "part4.toml"),
                    "--controller-scene", str(tmp_path / "believed.toml"), "--targets", "10", "--runs", "1")
    assert result.exit_code == 2 and "has no part '4'" in result.stderr


SCRIPTED_EVAL = ("--controller", "scripted", "--targets", "-20,20", "--runs", "1")


def test_an_out_folder_that_holds_results_is_kept_unless_forced(tmp_path):
    out = tmp_path / "ev"
    assert invoke(*SCRIPTED_EVAL, "--out", str(out)).exit_code == 0
    before = (out / "results.json").read_text()
    again = invoke(*SCRIPTED_EVAL, "--seed", "1", "--out", str(out))
    assert again.exit_code == 2 and "already holds results; give --force" in again.stderr
    assert (out / "results.json").read_text() == before
    forced = invoke(*SCRIPTED_EVAL, "--seed", "1", "--out", str(out), "--force")
    assert forced.exit_code == 0 and json.loads((out / "results.json").read_text())["seed"] == 1


def test_the_table_gives_success_per_part_and_no_spread_for_single_runs():
    result = runner.invoke(app, ["eval", *SCRIPTED_EVAL, "--parts", "1,2"], env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0] == "scripted, 1 run per cell:"
    assert invoke(*SCRIPTED_EVAL[:-1], "2").stdout.splitlines()[0] == "scripted, 2 runs per cell:"
    assert max(map(len, lines)) <= 80
    assert "per part: 1 100.0%, 2 100.0%" in lines
    rows = [line for line in lines if line.startswith("│ mujoco")]
    assert len(rows) == 4 and all(row.split("│")[7].strip() == "-" for row in rows)  # the std column


def test_a_sweep_shows_its_progress_on_a_terminal_and_none_on_a_log_or_with_json(monkeypatch):
    assert "2/2" not in invoke(*SCRIPTED_EVAL).stderr  # a log: rich would print the finished bar, a line before any error
    monkeypatch.setenv("TTY_COMPATIBLE", "1")  # rich's word that stderr is a terminal
    shown = invoke(*SCRIPTED_EVAL)
    assert "cells" in shown.stderr and "2/2" in shown.stderr
    assert "2/2" not in invoke(*SCRIPTED_EVAL, "--json").stderr


@pytest.mark.slow
def test_ctrl_c_during_a_sweep_says_nothing_was_written(tmp_path):
    out = tmp_path / "ev"
    proc = subprocess.Popen([sys.executable, "-m", "pivotctl", "eval", EXAMPLE, "--backend", "all", "--targets",
                             "-40:40:1", "--runs", "10", "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # Python's own handler
    deadline = time.time() + 60
    while not out.is_dir() and time.time() < deadline:  # the folder appears, locked, as the sweep starts
        time.sleep(0.1)
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("pivotctl: interrupted after ") and last.endswith(" of 162 cells; no results were written")
    assert "Traceback" not in err and not out.exists()


def test_plot_of_one_source_writes_beside_evals_figure_and_of_several_needs_out(tmp_path):
    out = tmp_path / "ev"
    assert invoke(*SCRIPTED_EVAL, "--parts", "1,2", "--out", str(out)).exit_code == 0
    evals = (out / "error_vs_target.png").read_bytes()
    for part, name in (("2", "error_vs_target-part2.png"), ("all", "error_vs_target-all-parts.png")):
        result = runner.invoke(app, ["plot", str(out), "--part", part])
        assert result.exit_code == 0 and result.stdout == f"wrote {out / name}\n", result.output
        assert plt.imread(out / name).shape[0] > 100
    assert (out / "error_vs_target.png").read_bytes() == evals  # eval's own figure, of every part, untouched
    (out / "notes.txt").write_text("mine")
    refused = invoke(*SCRIPTED_EVAL, "--out", str(out), "--force")
    assert refused.exit_code == 2 and "holds files eval does not write (notes.txt)" in refused.stderr
    (out / "notes.txt").unlink()
    forced = invoke(*SCRIPTED_EVAL, "--out", str(out), "--force")  # plot's figures show the results it replaces
    assert forced.exit_code == 0, forced.stderr
    assert sorted(p.name for p in out.iterdir()) == ["error_vs_target.png", "results.csv", "results.json"]
    several = runner.invoke(app, ["plot", str(out), str(out)])
    assert several.exit_code == 2 and "give --out FILE.png for a plot of several sources" in several.stderr


def test_plot_replaces_only_a_figure_it_wrote_unless_forced_and_never_evals_own(tmp_path):
    out = tmp_path / "ev"
    assert invoke(*SCRIPTED_EVAL, "--parts", "1", "--out", str(out)).exit_code == 0
    for _ in range(2):  # its own figure, drawn again
        assert runner.invoke(app, ["plot", str(out)]).exit_code == 0
    mine = tmp_path / "mine.png"
    plt.imsave(mine, [[0.0, 1.0], [1.0, 0.0]])
    before = mine.read_bytes()
    refused = runner.invoke(app, ["plot", str(out), "--out", str(mine)])
    assert refused.exit_code == 2 and "pivotctl plot did not write it; nothing is written over" in refused.stderr
    assert mine.read_bytes() == before
    assert runner.invoke(app, ["plot", str(out), "--out", str(mine), "--force"]).exit_code == 0
    assert mine.read_bytes() != before
    evals = (out / "error_vs_target.png").read_bytes()
    for force in ([], ["--force"]):
        result = runner.invoke(app, ["plot", str(out), "--out", str(out / "error_vs_target.png"), *force])
        assert result.exit_code == 2 and "is eval's own figure; plot writes beside it" in result.stderr
    assert (out / "error_vs_target.png").read_bytes() == evals
    (tmp_path / "folder.png").mkdir()
    result = runner.invoke(app, ["plot", str(out), "--out", str(tmp_path / "folder.png"), "--force"])
    assert result.exit_code == 2 and "is not a regular file" in result.stderr
