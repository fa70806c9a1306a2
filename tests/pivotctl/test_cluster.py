"""Ray as pivotctl runs it: sweeps and seeds as tasks on a real local cluster, the same results as locally,
work that survives a killed worker, and a Ray of its own that stays on 127.0.0.1 and goes when done."""

import csv
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest
from typer.testing import CliRunner

from pivotctl.cli import app

runner = CliRunner()
EXAMPLE = str(Path(__file__).parents[2] / "examples" / "policy-position-part1")
LOOPBACK = {"127.0.0.1", "::ffff:127.0.0.1", "::1"}
RAY_DAEMONS = {"gcs_server", "raylet"}


def eval_json(*args: str) -> dict:
    result = runner.invoke(app, ["eval", EXAMPLE, "--backend", "all", "--json", *args])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def ray_processes() -> list[psutil.Process]:
    """This test process's Ray daemons and workers."""
    return [p for p in psutil.Process().children(recursive=True) if p.name() in RAY_DAEMONS or p.name().startswith("ray::")]


def test_a_sweep_on_ray_gives_the_cells_of_the_local_workers(ray_cluster):
    args = ("--parts", "1,2", "--targets", "-25,5,30", "--runs", "3", "--seed", "4")
    assert eval_json(*args, "--executor", "ray")["cells"] == eval_json(*args)["cells"]


def test_a_worker_killed_mid_sweep_still_gives_the_whole_result(ray_cluster):
    args = ("--targets", "-30,-10,10,30", "--runs", "25")
    killed: list[int] = []

    def kill_a_busy_worker() -> None:
        deadline = time.time() + 60
        while not killed and time.time() < deadline:
            for p in ray_processes():
                if p.name() == "ray::run_cell":
                    p.kill()
                    killed.append(p.pid)
                    return
            time.sleep(0.01)

    killer = threading.Thread(target=kill_a_busy_worker)
    killer.start()
    on_ray = eval_json(*args, "--executor", "ray")
    killer.join()
    assert killed, "no worker was running a cell"
    assert not psutil.pid_exists(killed[0]) or psutil.Process(killed[0]).status() == psutil.STATUS_ZOMBIE
    assert on_ray["cells"] == eval_json(*args)["cells"]


def test_the_ray_cluster_listens_on_loopback_only_with_no_dashboard_and_no_usage_statistics(ray_cluster):
    processes = ray_processes()
    assert RAY_DAEMONS <= {p.name() for p in processes}
    listening = {c.laddr.ip for p in processes for c in p.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN}
    assert listening and listening <= LOOPBACK
    heads = [p for p in processes if any(arg.endswith("dashboard.py") for arg in p.cmdline())]
    assert all("--disable-frontend" in p.cmdline() for p in heads)  # Ray's head process serves no web dashboard
    for p in processes:
        if p.name() in RAY_DAEMONS or p in heads:
            assert p.environ().get("RAY_USAGE_STATS_ENABLED") == "0", p.name()


def test_a_sweep_without_an_address_starts_its_own_ray_and_stops_it(tmp_path):
    code = f"""
import json, sys, psutil
from pivotctl.cli import main
sys.argv = ["pivotctl", "eval", {EXAMPLE!r}, "--targets", "0", "--runs", "1", "--executor", "ray", "--json"]
try:
    main()
except SystemExit as exit:
    ray = [p.name() for p in psutil.Process().children(recursive=True) if p.is_running() and p.status() != "zombie"]
    print(json.dumps({{"code": exit.code, "left": [n for n in ray if n in {sorted(RAY_DAEMONS)!r}]}}))
"""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    report, outcome = done.stdout.strip().splitlines()[-1], json.loads(done.stdout.split("\n", 1)[0])
    assert json.loads(report) == {"code": 0, "left": []}, done.stderr
    assert outcome["summary"]["success_rate"] == 1.0


def episodes(run_dir: Path) -> list[tuple[str, str]]:
    with (run_dir / "episodes.csv").open() as f:
        return [(row["return"], row["length"]) for row in csv.DictReader(f)]


def test_two_seeds_train_on_ray_as_they_do_one_after_another(ray_cluster, tmp_path):
    for executor in ("local", "ray"):
        result = runner.invoke(app, ["train", "--preset", "smoke", "--seeds", "0,1", "--executor", executor,
                                     "--out", str(tmp_path / executor), "--json"])
        assert result.exit_code == 0, result.output
        report = json.loads(result.stdout)
        assert [row["seed"] for row in report["seeds"]] == [0, 1]
        assert json.loads((tmp_path / executor / "summary.json").read_text()) == report
    for seed in ("seed0", "seed1"):
        assert episodes(tmp_path / "ray" / seed) == episodes(tmp_path / "local" / seed)
    assert episodes(tmp_path / "ray" / "seed0") != episodes(tmp_path / "ray" / "seed1")


@pytest.mark.parametrize(("args", "message"), [
    (["eval", EXAMPLE, "--executor", "ray", "--workers", "2"], "--workers sets local worker processes"),
    (["eval", EXAMPLE, "--address", "127.0.0.1:1"], "--address names a Ray cluster"),
    (["eval", EXAMPLE, "--executor", "slurm"], "unknown executor 'slurm'"),
    (["train", "--executor", "ray"], "--executor and --address run the seeds of --seeds"),
    (["train", "--seeds", "0,x"], "--seeds must be whole numbers"),
    (["train", "--seeds", "1,1"], "each once"),
    (["train", "--seeds", "0,1", "--seed", "3"], "drop --seed"),
])
def test_executor_options_out_of_place_are_refused_in_one_line(args, message):
    result = runner.invoke(app, args)
    assert result.exit_code == 2 and message in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_an_address_where_no_ray_listens_is_one_line(tmp_path):
    code = f"""
import sys
from pivotctl.cli import main
sys.argv = ["pivotctl", "eval", {EXAMPLE!r}, "--targets", "0", "--runs", "1", "--executor", "ray",
            "--address", "127.0.0.1:9"]
main()
"""
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith("pivotctl: error: cannot reach the Ray at 127.0.0.1:9")
