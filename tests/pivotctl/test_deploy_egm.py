"""``pivotctl deploy --driver egm`` against ``pivotctl emulate egm`` in a process of its own, over real
sockets on 127.0.0.1: the two-terminal rehearsal, the link's losses and faults, and the emulator's death."""

import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import psutil
import pytest
from typer.testing import CliRunner

from pivotctl.cli import app
from pivotctl.robots.egm import RobotFeedback, encode_robot
from pivotctl.robots.part_stream import PartMessage, encode
from pivotctl.rules import success_band

runner = CliRunner()
EXAMPLE = str(Path(__file__).parents[2] / "examples" / "policy-deploy" / "export")


@pytest.fixture
def robot_file(tmp_path, cell_ports) -> Path:
    """A robot file at EGM's 250 Hz with free loopback ports, for the emulator and deploy alike."""
    path = tmp_path / "robot.toml"
    path.write_text("period = 0.004\n" + "".join(f"[{name}]\nport = {table['port']}\n" for name, table in cell_ports.items()))
    return path


class Emulator:
    """``pivotctl emulate egm`` in its own process; it exits by itself after its runs (or a minute)."""

    def __init__(self, robot: Path, *options: str) -> None:
        self.robot = robot
        self.process = subprocess.Popen(
            [sys.executable, "-m", "pivotctl", "emulate", "egm", "--robot", str(robot), "--max-time", "60", "--json",
             *options], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        assert self.wait_for(lambda: any(line.startswith("emulating on 127.0.0.1") for line in self.lines), 30), \
            self.lines

    def _read(self) -> None:
        for line in self.process.stderr:
            self.lines.append(line.rstrip())

    def wait_for(self, condition, timeout: float = 20.0) -> bool:
        deadline = time.monotonic() + timeout
        while not condition() and time.monotonic() < deadline and self.process.poll() is None:
            time.sleep(0.02)
        return condition()

    def runs_ended(self) -> int:
        return sum(line.startswith("run ") for line in self.lines)

    def deploy(self, target: float, *options: str) -> dict:
        """Deploy the example policy to ``target`` and wait until the emulator has ended the run."""
        before = self.runs_ended()
        result = runner.invoke(app, ["deploy", EXAMPLE, "--driver", "egm", "--robot", str(self.robot),
                                     "--target", str(target), "--json", *options])
        assert self.wait_for(lambda: self.runs_ended() > before), self.lines
        return {"exit_code": result.exit_code, "stderr": result.stderr} | json.loads(result.stdout or "{}")

    def finish(self) -> dict:
        """The emulator's summary once it has exited."""
        stdout, _ = self.process.communicate(timeout=60)
        return json.loads(stdout)

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait(10)


@pytest.fixture
def emulate(robot_file):
    started = []

    def start(*options: str) -> Emulator:
        started.append(Emulator(robot_file, *options))
        return started[-1]

    yield start
    for emulator in started:
        emulator.kill()


def mid_run(robot_file: Path, act) -> threading.Thread:
    """A thread that calls ``act`` half a second after deploy (in this process) has bound its EGM port:
    well into the run, which takes about 1.5 s in real time."""
    port = tomllib.loads(robot_file.read_text())["egm"]["port"]

    def wait_then_act() -> None:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if any(c.laddr.port == port for c in psutil.Process().net_connections(kind="udp")):
                time.sleep(0.5)
                act()
                return
            time.sleep(0.01)

    thread = threading.Thread(target=wait_then_act, daemon=True)
    thread.start()
    return thread


def mock_deploy(robot: Path, target: float, seed: int, plant: str) -> dict:
    result = runner.invoke(app, ["deploy", EXAMPLE, "--robot", str(robot), "--target", str(target),
                                 "--seed", str(seed), "--plant", plant, "--json"])
    return json.loads(result.stdout)


@pytest.mark.parametrize(("plant", "targets"), [("mujoco", (-30.0, 5.0, 30.0)), ("pybullet", (-20.0, 25.0))])
def test_the_policy_pivots_over_egm_as_it_does_on_the_in_process_mock(emulate, robot_file, plant, targets):
    emulator = emulate("--plant", plant, "--seed", "3", "--runs", str(len(targets)))
    deployed = [emulator.deploy(target) for target in targets]
    served = emulator.finish()
    for k, (target, report) in enumerate(zip(targets, deployed, strict=True)):
        assert report["exit_code"] == 0 and report["outcome"] == "success", report
        assert report["driver"] == "egm" and report["timing"]["period_us"] == 4000
        mock = mock_deploy(robot_file, target, 3 + k, plant)  # the same cell, perturbed by the same seed
        assert mock["outcome"] == "success"
        assert report["final_error"] == pytest.approx(mock["final_error"], abs=success_band(target))
        assert report["time_to_success"] == pytest.approx(mock["time_to_success"], rel=0.15)
        run = served["runs"][k]
        assert (run["seed"], run["held"], run["stop"]) == (3 + k, True, None)
        assert run["part_angle"] == pytest.approx(target, abs=success_band(target) + 0.5)
        assert run["round_trip_ms"]["median"] < 4.0


def test_five_percent_loss_and_two_ms_jitter_are_survived(emulate):
    emulator = emulate("--loss", "0.05", "--jitter", "2", "--seed", "1", "--runs", "2")
    reports = [emulator.deploy(target) for target in (20.0, -25.0)]
    served = emulator.finish()
    for report in reports:
        assert report["exit_code"] == 0 and report["outcome"] == "success", report
    assert sum(run["answers_dropped"] for run in served["runs"]) > 0  # the link lost answers, and deploy waited in
    assert sum(report["timing"]["late_cycles"] for report in reports) > 0  # vain for messages and answered again
    assert all(run["stop"] is None and run["held"] for run in served["runs"])


def test_the_emulator_killed_mid_run_is_a_fault_a_stop_and_exit_1_in_one_line(emulate, robot_file):
    emulator = emulate("--realtime")
    timer = mid_run(robot_file, emulator.process.kill)
    result = runner.invoke(app, ["deploy", EXAMPLE, "--driver", "egm", "--robot", str(robot_file), "--target", "30",
                                 "--json"])
    timer.join()
    report = json.loads(result.stdout)
    assert result.exit_code == 1 and report["outcome"] == "fault"
    # the first of the cell's links to notice; braking on R then meets the silent controller, if not first
    assert re.search("did not answer|stopped sending", report["faults"][0])
    assert all(re.search("did not answer|stopped sending", fault) for fault in report["faults"])
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pivotctl: fault: driver: ") and "Traceback" not in result.stderr


def controller_message(sequence: int) -> bytes:
    return encode_robot(RobotFeedback(sequence, 0, [0.0] * 6, [0.0] * 6, True, True))


@pytest.mark.parametrize(("port", "datagram", "fault"), [
    ("egm", b"\x08\x96\x01garbage", "not an EGM robot message"),
    ("egm", controller_message(0), "EGM messages out of order: sequence 0 came after"),
    ("part_sensor", b"garbage", "a part-angle datagram of 7 bytes"),
    ("part_sensor", encode(PartMessage(0, 0.0, 30.0, 0.0, True)), "part-angle readings out of order: sequence 0"),
])
def test_a_malformed_or_out_of_order_datagram_mid_run_is_a_fault(emulate, robot_file, port, datagram, fault):
    emulator = emulate("--realtime")
    time.sleep(0.5)  # the emulator's sequence numbers move on before deploy starts
    target_port = tomllib.loads(robot_file.read_text())[port]["port"]

    def inject() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(datagram, ("127.0.0.1", target_port))

    timer = mid_run(robot_file, inject)
    report = emulator.deploy(30.0)
    timer.join()
    assert report["exit_code"] == 1 and report["outcome"] == "fault", report
    assert fault in report["faults"][0] and len(report["faults"]) == 1  # and the brake then went as it should:
    assert "robot stopped" not in emulator.lines[-1]  # within the limits, as the emulated controller checks
    assert report["setpoints"]["R"]["max_velocity"] <= report["setpoints"]["R"]["limit_velocity"] * (1 + 1e-6)
    assert len(report["stderr"].strip().splitlines()) == 1


def test_nothing_listens_on_or_sends_to_any_address_but_loopback(emulate, robot_file):
    emulator = emulate("--realtime", "--runs", "1", "--policy", EXAMPLE)
    deploy = subprocess.Popen([sys.executable, "-m", "pivotctl", "deploy", EXAMPLE, "--driver", "egm", "--robot",
                               str(robot_file), "--target", "-15", "--json"], stdout=subprocess.PIPE, text=True)
    seen: dict[str, set] = {"emulator": set(), "deploy": set()}
    while deploy.poll() is None:
        for name, pid in (("emulator", emulator.process.pid), ("deploy", deploy.pid)):
            try:
                seen[name] |= {(c.laddr, c.raddr) for c in psutil.Process(pid).net_connections(kind="inet")}
            except psutil.NoSuchProcess:
                pass
        time.sleep(0.02)
    assert json.loads(deploy.communicate(timeout=30)[0])["outcome"] == "success"
    emulator.finish()
    # the emulator: EGM, part sender, Modbus server (and the connection it accepted); deploy: EGM, part, Modbus
    assert len({laddr for laddr, _ in seen["emulator"]}) >= 3 and len({laddr for laddr, _ in seen["deploy"]}) >= 3
    for name, sockets in seen.items():
        assert all(laddr.ip == "127.0.0.1" and (not raddr or raddr.ip == "127.0.0.1") for laddr, raddr in sockets), name


@pytest.mark.parametrize(("args", "message"), [
    (["emulate", "egm", "--loss", "0.9"], "--loss must be between 0 and 0.5"),
    (["emulate", "egm", "--jitter", "4"], "--jitter must be at least 0 and below the 4 ms cycle"),
    (["emulate", "egm", "--plant", "gazebo"], "unknown plant 'gazebo'"),
    (["emulate", "egm", "--part", "9"], "unknown part '9'"),
    (["deploy", EXAMPLE, "--driver", "egm", "--latency", "2"], "--latency is an option of the mock driver"),
    (["deploy", EXAMPLE, "--driver", "egm", "--plant", "pybullet"], "--plant is an option of the mock driver"),
    (["deploy", EXAMPLE, "--driver", "egm", "--seed", "5"], "--seed is an option of the mock driver"),
    (["emulate", "egm", "--policy", EXAMPLE, "--scene", "cell.toml"], "--policy brings its own cell"),
])
def test_bad_emulator_and_egm_options_are_one_line_and_exit_2(args, message):
    result = runner.invoke(app, args)
    assert result.exit_code == 2 and message in result.stderr and len(result.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(("text", "command", "message"), [
    ('[egm]\nhost = "10.0.0.5"\n', "emulate", r"127.0.0.1 only; the robot file's \[egm\] host is 10.0.0.5"),
    ("period = 0.002\n", "emulate", "EGM's cycle is a multiple of 4 ms"),
    ("period = 0.002\n", "deploy", "EGM's cycle is a multiple of 4 ms"),
    ("[gripper]\nport = 0\n", "deploy", "gripper.port .* must be between 1 and 65535"),
    ("[egm\n", "deploy", "malformed TOML"),
])
def test_a_bad_robot_file_is_one_line_and_exit_2(tmp_path, text, command, message):
    path = tmp_path / "robot.toml"
    path.write_text(text)
    args = ["emulate", "egm"] if command == "emulate" else ["deploy", EXAMPLE, "--driver", "egm"]
    result = runner.invoke(app, [*args, "--robot", str(path)])
    assert result.exit_code == 2 and len(result.stderr.strip().splitlines()) == 1
    assert re.search(message, result.stderr), result.stderr


def test_deploy_with_no_cell_listening_is_one_line_and_exit_1(robot_file):
    result = runner.invoke(app, ["deploy", EXAMPLE, "--driver", "egm", "--robot", str(robot_file), "--json"])
    assert result.exit_code == 1 and json.loads(result.stdout)["outcome"] == "fault"
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot reach the gripper at 127.0.0.1:" in lines[0]
    shown = runner.invoke(app, ["deploy", EXAMPLE, "--driver", "egm", "--robot", str(robot_file)]).stdout
    assert shown.startswith("fault: ") and "0 cycles" in shown and "streamed setpoints" not in shown


def test_ctrl_c_ends_the_emulator_with_the_runs_it_served(emulate):
    emulator = emulate()
    assert emulator.deploy(10.0)["outcome"] == "success"
    emulator.process.send_signal(signal.SIGINT)
    served = emulator.finish()
    assert emulator.process.returncode == 0 and served["interrupted"] and len(served["runs"]) == 1
