"""Ray as pivotctl runs it: sweeps and seeds as tasks on a real local cluster, the same results as locally,
work that survives a killed worker, a Ray of its own that stays on 127.0.0.1 and goes when done, an address
that is not a Ray head refused within 10 s in one line, and a Ray reached at 127.0.0.1 that stays there."""

import contextlib
import csv
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest
from typer.testing import CliRunner

from pivotctl import cluster
from pivotctl.cli import app

runner = CliRunner()
EXAMPLE = str(Path(__file__).parents[2] / "examples" / "policy-position-part1")
SHORT_EPISODES = Path(__file__).parents[1] / "short_episodes.toml"  # a training run's evaluations end sooner
LOOPBACK = {"127.0.0.1", "::ffff:127.0.0.1", "::1"}
RAY_DAEMONS = {"gcs_server", "raylet"}


def eval_json(*args: str) -> dict:
    result = runner.invoke(app, ["eval", EXAMPLE, "--backend", "all", "--json", *args])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def ray_processes() -> list[psutil.Process]:
    """This test process's Ray daemons and workers."""
    return [p for p in psutil.Process().children(recursive=True) if p.name() in RAY_DAEMONS or p.name().startswith("ray::")]


@pytest.mark.slow
def test_a_sweep_on_ray_gives_the_cells_of_the_local_workers(ray_cluster):
    args = ("--parts", "1,2", "--targets", "-25,30", "--runs", "2", "--seed", "4")
    assert eval_json(*args, "--executor", "ray")["cells"] == eval_json(*args)["cells"]


@pytest.mark.slow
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


@pytest.mark.slow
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
    (tmp_path / "home").mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_") or k == "RAY_TMPDIR"}
    env["HOME"] = str(tmp_path / "home")
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    report, outcome = done.stdout.strip().splitlines()[-1], json.loads(done.stdout.split("\n", 1)[0])
    assert json.loads(report) == {"code": 0, "left": []}, done.stderr
    assert outcome["summary"]["success_rate"] == 1.0
    assert list((tmp_path / "home").iterdir()) == []  # Ray's token stays in its processes' environment


def episodes(run_dir: Path) -> list[tuple[str, str]]:
    with (run_dir / "episodes.csv").open() as f:
        return [(row["return"], row["length"]) for row in csv.DictReader(f)]


@pytest.mark.slow
def test_two_seeds_train_on_ray_as_they_do_one_after_another(ray_cluster, tmp_path):
    for executor in ("local", "ray"):
        result = runner.invoke(app, ["train", "--preset", "smoke", "--scene", str(SHORT_EPISODES), "--seeds", "0,1",
                                     "--executor", executor, "--out", str(tmp_path / executor), "--json"])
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
    (["train", "--seeds", "1,1"], "--seeds '1,1' names '1' twice"),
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


class NotRay:
    """A TCP server on 127.0.0.1 that is not a Ray head: it accepts, then stays silent or sends junk; it serves
    at most a few connections, and only while the test runs."""

    def __init__(self, junk: bytes | None) -> None:
        self.junk, self.server = junk, socket.create_server(("127.0.0.1", 0))
        self.server.settimeout(30)
        self.port, self.accepted = self.server.getsockname()[1], []
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        with contextlib.suppress(OSError):
            while len(self.accepted) < 8:
                conn, peer = self.server.accept()
                self.accepted.append(conn)
                if self.junk is not None:
                    conn.sendall(self.junk)

    def close(self) -> None:
        self.server.close()
        for conn in self.accepted:
            conn.close()


def pivotctl_eval(address: str, tmp_path: Path, env: dict[str, str] | None = None,
                  before: str = "") -> tuple[subprocess.CompletedProcess, float]:
    """``pivotctl eval`` of a one-cell sweep on the Ray at ``address``, as its own process (after the code
    ``before``), and its wall time."""
    code = f"""
import sys
from pivotctl.cli import main
{before}
sys.argv = ["pivotctl", "eval", {EXAMPLE!r}, "--backend", "all", "--targets", "0", "--runs", "1", "--executor", "ray",
            "--address", {address!r}, "--json"]
main()
"""
    start = time.monotonic()
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=120)
    return done, time.monotonic() - start


@pytest.mark.parametrize("junk", [None, b"HTTP/1.1 400 Bad Request\r\n\r\n", b"\x00" * 64, os.urandom(4096)],
                         ids=["silent", "http", "zeros", "random"])
@pytest.mark.slow
def test_an_address_where_something_else_listens_is_refused_within_10_s_in_one_line(junk, tmp_path):
    server = NotRay(junk)
    try:
        done, seconds = pivotctl_eval(f"127.0.0.1:{server.port}", tmp_path)
    finally:
        server.close()
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert lines[0].startswith(f"pivotctl: error: cannot reach the Ray at 127.0.0.1:{server.port}")
    assert lines[0].endswith("not a Ray head") and seconds < 10
    assert server.accepted and done.stdout == ""


@pytest.mark.slow
def test_a_grpc_server_that_is_not_a_ray_head_is_refused_within_10_s_in_one_line(ray_cluster, tmp_path):
    import ray

    raylet = next(node for node in ray.nodes() if node["Alive"])["NodeManagerPort"]  # Ray's gRPC, but no head
    timed = """
import json, time
from pivotctl import cluster
start = time.monotonic()
try:
    cluster.start(address=ADDRESS)
except cluster.ClusterError as refusal:
    print(json.dumps({"seconds": time.monotonic() - start, "refusal": str(refusal)}))
""".replace("ADDRESS", repr(f"127.0.0.1:{raylet}"))
    done, _ = pivotctl_eval(f"127.0.0.1:{raylet}", tmp_path, before=timed)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert lines[0].startswith(f"pivotctl: error: cannot start or reach the Ray at 127.0.0.1:{raylet}")
    refused = json.loads(done.stdout)
    assert refused["seconds"] < 10 and refused["refusal"] in lines[0]


@pytest.mark.slow
def test_a_ray_head_on_127_0_0_1_is_reached_there_and_reports_only_127_0_0_1(ray_cluster, tmp_path):
    import ray

    head = ray.get_runtime_context().gcs_address
    port = head.rpartition(":")[2]
    report = """
import dataclasses, json
from pivotctl import cluster
cluster.start(address=ADDRESS)
print(json.dumps(dataclasses.asdict(cluster.placement())))
cluster.stop()
""".replace("ADDRESS", repr(head))
    # this session's token and temp folder, not the pin of its own Ray's environment: pivotctl pins a connection itself
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_") or k in ("RAY_AUTH_TOKEN", "RAY_TMPDIR")}
    done, _ = pivotctl_eval(f"localhost:{port}", tmp_path, env=env, before=report)
    assert done.returncode == 0, done.stderr
    placement, outcome = (json.loads(line) for line in done.stdout.split("\n", 1))
    assert placement["gcs_address"] == head == f"127.0.0.1:{port}" and placement["driver_ip"] == "127.0.0.1"
    assert set(placement["node_ips"]) == {"127.0.0.1"}
    assert outcome["cells"] == eval_json("--targets", "0", "--runs", "1")["cells"]


def test_a_ray_imported_before_pivotctl_could_pin_it_is_refused_before_it_connects(ray_cluster, monkeypatch):
    import ray

    head = ray.get_runtime_context().gcs_address
    for name in {**cluster.CONNECT_ENV, **cluster.PINNED_ENV}:
        monkeypatch.delenv(name, raising=False)  # what start() sets, as it was after the test
    monkeypatch.setattr(ray.util, "get_node_ip_address", lambda: "192.0.2.2")  # what an unpinned Ray would use
    with pytest.raises(cluster.ClusterError, match="cannot keep the Ray at .* on 127.0.0.1: .* would use 192.0.2.2"):
        cluster.start(address=head)
    assert ray.is_initialized() and ray.get_runtime_context().gcs_address == head  # the session's Ray untouched


@pytest.mark.parametrize(("host", "port", "reported", "refused"), [
    ("127.0.0.1", 6379, ("127.0.0.1:6379", "127.0.0.1", ("127.0.0.1",)), None),
    ("127.0.0.1", None, ("127.0.0.1:41234", "127.0.0.1", ("127.0.0.1", "127.0.0.1")), None),
    ("127.0.0.1", 6379, ("192.0.2.2:6379", "192.0.2.2", ("192.0.2.2",)), "reports its head at 192.0.2.2:6379"),
    ("127.0.0.1", 6379, ("127.0.0.1:6380", "127.0.0.1", ("127.0.0.1",)), "reports its head at 127.0.0.1:6380"),
    ("127.0.0.1", 6379, ("127.0.0.1:6379", "192.0.2.2", ("127.0.0.1",)), "reports nodes at 192.0.2.2, not only"),
    ("127.0.0.1", 6379, ("127.0.0.1:6379", "127.0.0.1", ("127.0.0.1", "10.0.0.7")), "reports nodes at 10.0.0.7"),
    ("127.0.0.1", None, ("192.0.2.2:41234", "192.0.2.2", ("192.0.2.2",)), "reports its head at 192.0.2.2:41234"),
    ("10.0.0.5", 6379, ("10.0.0.5:6379", "10.0.0.9", ("10.0.0.5", "10.0.0.9")), None),  # several machines, as asked
    ("10.0.0.5", 6379, ("10.0.0.6:6379", "10.0.0.9", ("10.0.0.6",)), "reports its head at 10.0.0.6:6379"),
])
def test_a_ray_that_reports_itself_elsewhere_than_asked_is_refused(host, port, reported, refused):
    placement = cluster.Placement(*reported)
    if refused is None:
        cluster.check_placement(host, port, placement)
    else:
        with pytest.raises(cluster.ClusterError, match=refused):
            cluster.check_placement(host, port, placement)


@pytest.mark.parametrize(("address", "message"), [
    ("127.0.0.1", "give the head node as HOST:PORT"),
    ("127.0.0.1:http", "give the head node as HOST:PORT"),
    ("127.0.0.1:70000", "give the head node as HOST:PORT"),
    (":6379", "give the head node as HOST:PORT"),
])
def test_an_address_that_is_not_host_and_port_is_refused_without_a_connection(address, message):
    with pytest.raises(cluster.ClusterError, match=message):
        cluster.check_address(address)


@pytest.mark.parametrize("address", ["127.0.0.2:6379", "127.1:6379", "[::1]:6379"])
def test_a_loopback_address_other_than_127_0_0_1_is_refused_without_a_connection(address):
    """Ray is pinned to 127.0.0.1 only: another loopback address would leave its processes unpinned."""
    with pytest.raises(cluster.ClusterError, match="give 127.0.0.1:PORT"):
        cluster.check_address(address)
