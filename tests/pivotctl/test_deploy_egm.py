"""``pivotctl deploy --driver egm`` against ``pivotctl emulate egm`` in a process of its own, over real
sockets on 127.0.0.1: the two-terminal rehearsal, the link's losses and faults, the emulator's death, and
the faults on the PC's side (a silent gripper, a flood of foreign datagrams during the brake, a deploy
stopped or killed mid-motion), each measured on the arm: where the stream ended and how fast."""

import contextlib
import json
import math
import re
import selectors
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
from pivotctl.deploy import BRAKE_TIME
from pivotctl.robots.egm import MAX_PACKET, RobotFeedback, decode_robot, decode_sensor, encode_robot, encode_sensor
from pivotctl.robots.limits import egm_limits
from pivotctl.robots.part_stream import PartMessage, encode
from pivotctl.rules import success_band
from pivotctl.scene import load_scene

runner = CliRunner()
EXAMPLE = str(Path(__file__).parents[2] / "examples" / "policy-deploy" / "export")


@pytest.fixture
def robot_file(tmp_path, cell_ports) -> Path:
    """A robot file at EGM's 250 Hz with free loopback ports, for the emulator and deploy alike."""
    path = tmp_path / "robot.toml"
    path.write_text("period = 0.004\n" + "".join(f"[{name}]\nport = {table['port']}\n" for name, table in cell_ports.items()))
    return path


class Emulator:
    """``pivotctl emulate egm`` in its own process; it exits by itself after its runs (or a minute). It starts
    with SIGINT's disposition ``sigint`` (SIG_IGN: as in a job a script starts with ``&``)."""

    def __init__(self, robot: Path, *options: str, sigint: signal.Handlers = signal.SIG_DFL) -> None:
        self.robot = robot
        self.process = subprocess.Popen(
            [sys.executable, "-m", "pivotctl", "emulate", "egm", "--robot", str(robot), "--max-time", "60", "--json",
             *options], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, sigint))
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

    def start(*options: str, sigint: signal.Handlers = signal.SIG_DFL) -> Emulator:
        started.append(Emulator(robot_file, *options, sigint=sigint))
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
@pytest.mark.slow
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
        # On a quiet machine the EGM run takes the mock's time (3.60 s against 3.56 s for -30 deg, 4 runs of 4).
        # Over real sockets the timing of the gripper's answers and of the actions is the machine's: on a loaded
        # one the arm's path parts from the mock's and a multi-attempt pivot can end at another attempt (1.69 s
        # and 2.92 s seen). It pivots as the mock does, in no more than twice the mock's time.
        assert report["time_to_success"] <= 2 * mock["time_to_success"]
        run = served["runs"][k]
        assert (run["seed"], run["held"], run["stop"]) == (3 + k, True, None)
        assert run["part_angle"] == pytest.approx(target, abs=success_band(target) + 0.5)
        assert run["round_trip_ms"]["median"] < 4.0


@pytest.mark.slow
def test_five_percent_loss_and_two_ms_jitter_are_survived(emulate):
    emulator = emulate("--loss", "0.05", "--jitter", "2", "--seed", "1", "--runs", "2")
    reports = [emulator.deploy(target) for target in (20.0, -25.0)]
    served = emulator.finish()
    for report in reports:
        assert report["exit_code"] == 0 and report["outcome"] == "success", report
    assert sum(run["answers_dropped"] for run in served["runs"]) > 0  # the link lost answers, and deploy waited in
    assert sum(report["timing"]["late_cycles"] for report in reports) > 0  # vain for messages and answered again
    assert all(run["stop"] is None and run["held"] for run in served["runs"])


@pytest.mark.slow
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


def send_from_another_socket(port: int, datagrams: list[bytes]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for datagram in datagrams:
            sock.sendto(datagram, ("127.0.0.1", port))


@pytest.mark.parametrize("datagram", [b"\x08\x96\x01garbage", controller_message(0)])
@pytest.mark.slow
def test_a_foreign_or_malformed_egm_datagram_mid_run_is_discarded(emulate, robot_file, datagram):
    emulator = emulate("--realtime")
    port = tomllib.loads(robot_file.read_text())["egm"]["port"]
    timer = mid_run(robot_file, lambda: send_from_another_socket(port, [datagram]))
    report = emulator.deploy(30.0)
    timer.join()
    assert report["exit_code"] == 0 and report["outcome"] == "success", report
    # deploy's socket is connected to the controller: the kernel discarded the datagram, which was never read
    assert report["timing"]["ignored_datagrams"] == 0 and "robot stopped" not in emulator.lines[-1]


@pytest.mark.parametrize(("port", "datagram", "fault"), [
    ("part_sensor", b"garbage", "a part-angle datagram of 7 bytes"),
    ("part_sensor", encode(PartMessage(0, 0.0, 30.0, 0.0, True)), "part-angle readings out of order: sequence 0"),
])
@pytest.mark.slow
def test_a_malformed_or_out_of_order_datagram_mid_run_is_a_fault(emulate, robot_file, port, datagram, fault):
    # a controller that waits a second for deploy: on a loaded machine a late cycle of deploy's would
    # otherwise end the session (RAPID stopped) before the datagram's own fault is seen
    robot_file.write_text(robot_file.read_text().replace("[egm]\n", "[egm]\nsilence_ms = 1000.0\n"))
    assert tomllib.loads(robot_file.read_text())["egm"]["silence_ms"] == 1000.0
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


@pytest.mark.slow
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
    ("[gripper]\nport = 0\n", "deploy", "gripper.port in .* must be between 1 and 65535, got 0"),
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
    assert "to rehearse without a robot, start `pivotctl emulate egm` first" in lines[0], lines[0]
    shown = runner.invoke(app, ["deploy", EXAMPLE, "--driver", "egm", "--robot", str(robot_file)]).stdout
    assert shown.startswith("fault: ") and "0 cycles" in shown and "streamed setpoints" not in shown


@pytest.mark.slow
def test_ctrl_c_ends_the_emulator_with_the_runs_it_served(emulate):
    emulator = emulate()
    assert emulator.deploy(10.0)["outcome"] == "success"
    emulator.process.send_signal(signal.SIGINT)
    served = emulator.finish()
    assert emulator.process.returncode == 0 and served["interrupted"] and len(served["runs"]) == 1, emulator.lines


@pytest.mark.parametrize(("sigint", "stop"), [(signal.SIG_DFL, signal.SIGTERM), (signal.SIG_IGN, signal.SIGINT)],
                         ids=["sigterm", "ctrl-c-in-a-scripts-background-job"])
@pytest.mark.slow
def test_a_stop_signal_ends_the_emulator_with_its_report_on_stdout(emulate, sigint, stop):
    """SIGTERM (what a service manager or ``kill`` sends) ends it as Ctrl-C does, its report printed; and Ctrl-C
    ends it even when it started with SIGINT ignored, as bash starts a script's ``&`` jobs."""
    emulator = emulate("--plant", "pybullet", sigint=sigint)
    emulator.process.send_signal(stop)
    served = emulator.finish()
    assert emulator.process.returncode == 0, emulator.lines
    assert served["interrupted"] and served["plant"] == "pybullet" and served["runs"] == [], served



class EgmTap:
    """A relay on the EGM link, between the emulated controller (which sends to ``port``) and deploy (on
    ``pc_port``), that records every target deploy sends: the arm as the controller sees it. Once R's
    velocity in the stream reaches ``speed`` (deg/s), ``action`` runs (in a thread of its own, so that the
    link goes on meanwhile). It relays for a minute at most."""

    def __init__(self, pc_port: int, speed: float, action) -> None:
        self.pc, self.speed, self.action = ("127.0.0.1", pc_port), speed, action
        self.controller_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.controller_side.bind(("127.0.0.1", 0))
        self.port = self.controller_side.getsockname()[1]
        self.pc_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.pc_side.bind(("127.0.0.1", 0))
        self.controller: tuple[str, int] | None = None
        self.stream: list[tuple[float, int, float]] = []
        """Each target: its arrival (time.monotonic()), its sequence number and R's angle, deg."""
        self.fired: float | None = None
        """When ``action`` ran (time.monotonic())."""
        self.fired_at_velocity = 0.0
        """R's velocity then, deg/s."""
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._relay, daemon=True)
        self._thread.start()

    def _relay(self) -> None:
        deadline = time.monotonic() + 60
        with selectors.DefaultSelector() as selector:
            selector.register(self.controller_side, selectors.EVENT_READ)
            selector.register(self.pc_side, selectors.EVENT_READ)
            while not self._done.is_set() and time.monotonic() < deadline:
                for key, _ in selector.select(0.05):
                    with contextlib.suppress(OSError):  # deploy not listening (yet, or any more)
                        data, sender = key.fileobj.recvfrom(MAX_PACKET + 1)
                        if key.fileobj is self.controller_side:
                            self.controller = sender
                            self.pc_side.sendto(data, self.pc)
                        else:
                            self.controller_side.sendto(data, self.controller)
                            self._record(data)

    def _record(self, data: bytes) -> None:
        sequence, _, joints = decode_sensor(data)
        self.stream.append((time.monotonic(), sequence, float(joints[5])))
        if self.fired is None and abs(self.velocities()[-1]) >= self.speed:
            self.fired, self.fired_at_velocity = time.monotonic(), self.velocities()[-1]
            threading.Thread(target=self.action, daemon=True).start()

    def velocities(self, since: float = 0.0) -> list[float]:
        """R's velocity in each target after the first (arrived at ``since`` or later), deg/s, by sequence number."""
        kept = [(sequence, r) for at, sequence, r in self.stream if at >= since]
        return [0.0] + [(r - before) / ((sequence - previous) * 0.004)
                        for (previous, before), (sequence, r) in zip(kept, kept[1:], strict=False)]

    def to_controller(self, datagram: bytes) -> None:
        """Send ``datagram`` to the controller as the PC."""
        self.controller_side.sendto(datagram, self.controller)

    def close(self) -> None:
        self._done.set()
        self._thread.join(5)
        self.controller_side.close()
        self.pc_side.close()


@pytest.fixture
def tapped(tmp_path, cell_ports):
    """An emulator (real time, one run) whose EGM link to deploy goes through an :class:`EgmTap`; yields a function
    of the tap's ``speed`` and ``action`` returning the emulator, the tap and deploy's robot file, with the
    robot file's extra ``[gripper]`` keys, if any, and its ``silence_ms`` (a test of something else than a
    stall gives it room for a loaded machine's pauses)."""
    made = []

    def make(speed: float, action, gripper: str = "", gripper_port: int | None = None, silence_ms: int = 100):
        tap = EgmTap(cell_ports["egm"]["port"], speed, action)
        files = []
        for name, egm_port, grip_port in (("controller", tap.port, cell_ports["gripper"]["port"]),
                                          ("pc", cell_ports["egm"]["port"], gripper_port or cell_ports["gripper"]["port"])):
            path = tmp_path / f"{name}.toml"
            path.write_text(f"period = 0.004\n[egm]\nport = {egm_port}\nsilence_ms = {silence_ms}\n"
                            f"[gripper]\nport = {grip_port}\n{gripper}"
                            f"[part_sensor]\nport = {cell_ports['part_sensor']['port']}\n")
            files.append(path)
        emulator = Emulator(files[0], "--realtime", "--runs", "1")
        made.append((emulator, tap))
        return emulator, tap, files[1]

    yield make
    for emulator, tap in made:
        emulator.kill()
        tap.close()


def deploy_process(robot: Path, target: float = 30.0) -> subprocess.Popen:
    """``pivotctl deploy --driver egm`` in a process of its own, for the signals a test sends it."""
    return subprocess.Popen([sys.executable, "-m", "pivotctl", "deploy", EXAMPLE, "--driver", "egm", "--robot",
                             str(robot), "--target", str(target), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finished(process: subprocess.Popen) -> dict:
    stdout, stderr = process.communicate(timeout=60)
    assert len(stderr.strip().splitlines()) <= 1 and "Traceback" not in stderr, stderr
    return {"exit_code": process.returncode, "stderr": stderr} | json.loads(stdout)


LIMITS = egm_limits(None, load_scene())
SPEED = math.degrees(LIMITS.joints["R"].max_velocity)
"""R's velocity limit, deg/s (the example policy's cell is the built-in one)."""
ACCELERATION_STEP = math.degrees(LIMITS.joints["R"].max_acceleration * LIMITS.period)
"""The most R's velocity may change in a cycle, deg/s."""
STILL = math.degrees(LIMITS.joints["R"].max_jerk * LIMITS.period**2 / 2)
"""The most R's velocity sheds in the last cycle of a stop at the jerk limit, deg/s: a slower stream is at rest."""


def assert_braked_to_rest(report: dict, run: dict, tap: EgmTap) -> None:
    """The stream, from where the fault or signal met it moving, came to rest within the brake's bound with every
    setpoint within the limits, and the controller never had to stop the robot."""
    assert tap.fired is not None and abs(tap.fired_at_velocity) >= tap.speed  # it was met mid-motion
    for joint in ("R", "finger"):
        stats = report["setpoints"][joint]
        for what in ("velocity", "acceleration", "jerk"):
            assert stats[f"max_{what}"] <= stats[f"limit_{what}"] * (1 + 1e-6), (joint, what, stats)
    assert not any(fault.startswith("brake") for fault in report["faults"]), report["faults"]
    braking = tap.velocities(since=tap.fired)
    assert max(abs(v) for v in braking) <= SPEED * (1 + 1e-6) and abs(braking[-1]) <= STILL, braking
    assert tap.stream[-1][0] - tap.fired <= BRAKE_TIME  # at rest within the brake's bound
    assert run["stop"] is None and abs(run["end_velocity_deg_s"]) <= STILL, run


@pytest.mark.slow
def test_a_flood_of_foreign_datagrams_during_the_brake_does_not_cut_it_short(tapped, cell_ports):
    deploy: list[subprocess.Popen] = []

    def terminate_and_flood() -> None:
        deploy[0].send_signal(signal.SIGTERM)  # the loop brakes, and meets the flood
        send_from_another_socket(cell_ports["egm"]["port"],
                                 [[b"\x08\x96\x01garbage", controller_message(10**6), b""][k % 3] for k in range(200)])

    emulator, tap, pc_robot = tapped(SPEED / 2, terminate_and_flood, silence_ms=500)
    deploy.append(deploy_process(pc_robot))
    report = finished(deploy[0])
    run = emulator.finish()["runs"][0]
    assert report["outcome"] == "interrupted" and report["faults"] == [], report["faults"]
    assert report["timing"]["ignored_datagrams"] == 0  # discarded by the kernel: deploy's socket is the controller's
    assert_braked_to_rest(report, run, tap)


@pytest.mark.slow
def test_a_sustained_flood_of_foreign_datagrams_during_the_brake_does_not_cut_it_short(tapped, cell_ports,
                                                                                        sustained_flood):
    deploy: list[subprocess.Popen] = []
    flood = sustained_flood(cell_ports["egm"]["port"])

    def terminate_and_flood() -> None:
        flood.start()
        time.sleep(0.2)  # the flood fills deploy's socket
        deploy[0].send_signal(signal.SIGTERM)  # the loop brakes, and meets the flood

    try:
        emulator, tap, pc_robot = tapped(SPEED / 2, terminate_and_flood)
        deploy.append(deploy_process(pc_robot))
        report = finished(deploy[0])
        run = emulator.finish()["runs"][0]
        sent = flood.sent()
    finally:
        flood.close()
    print(f"sustained flood during the brake: {sent} datagrams sent, {report['timing']['ignored_datagrams']} ignored, "
          f"end velocity {run['end_velocity_deg_s']:+.3f} deg/s, stop {run['stop']}")
    assert sent >= 50_000
    assert report["outcome"] == "interrupted" and report["faults"] == [], report["faults"]
    assert_braked_to_rest(report, run, tap)


@pytest.mark.slow
def test_a_sustained_flood_of_foreign_datagrams_mid_run_neither_stalls_nor_stops_it(tapped, cell_ports, sustained_flood):
    flood = sustained_flood(cell_ports["egm"]["port"])
    try:
        emulator, tap, pc_robot = tapped(SPEED / 2, flood.start)
        report = finished(deploy_process(pc_robot))
        run = emulator.finish()["runs"][0]
        sent = flood.sent()
    finally:
        flood.close()
    print(f"sustained flood mid-run: {sent} datagrams sent, {report['timing']['ignored_datagrams']} ignored, "
          f"{report['timing']['late_cycles']} late cycles, end velocity {run['end_velocity_deg_s']:+.3f} deg/s, "
          f"stop {run['stop']}")
    assert sent >= 50_000 and tap.fired is not None  # met mid-motion
    assert report["exit_code"] == 0 and report["outcome"] == "success" and report["faults"] == [], report
    for joint in ("R", "finger"):
        stats = report["setpoints"][joint]
        for what in ("velocity", "acceleration", "jerk"):
            assert stats[f"max_{what}"] <= stats[f"limit_{what}"] * (1 + 1e-6), (joint, what, stats)
    assert run["stop"] is None and abs(run["end_velocity_deg_s"]) <= STILL, run


class SilentGripperProxy:
    """A TCP relay between deploy and the emulator's gripper that, once ``silence`` is set, keeps the connection
    open and takes the requests but answers none: a gripper that never answers."""

    def __init__(self, gripper: tuple[str, int]) -> None:
        self.gripper, self.silence = gripper, threading.Event()
        self.server = socket.create_server(("127.0.0.1", 0))
        self.server.settimeout(30)
        self.port = self.server.getsockname()[1]
        self._thread = threading.Thread(target=self._relay, daemon=True)
        self._thread.start()

    def _relay(self) -> None:
        with contextlib.suppress(OSError), self.server, self.server.accept()[0] as pc, \
                socket.create_connection(self.gripper, timeout=30) as gripper:
            pc.settimeout(30)
            for _ in range(10**5):  # bounded: one request and its answer per turn
                request = pc.recv(4096)
                if not request:
                    return
                if not self.silence.is_set():
                    gripper.sendall(request)
                    pc.sendall(gripper.recv(4096))

    def close(self) -> None:
        self.server.close()
        self._thread.join(35)


@pytest.mark.slow
def test_a_gripper_that_falls_silent_mid_motion_is_one_fault_and_the_arm_brakes_over_egm(tapped, cell_ports):
    proxy = SilentGripperProxy(("127.0.0.1", cell_ports["gripper"]["port"]))
    try:
        emulator, tap, pc_robot = tapped(SPEED / 2, proxy.silence.set, gripper="timeout_ms = 50\n",
                                         gripper_port=proxy.port, silence_ms=500)
        report = finished(deploy_process(pc_robot))
        run = emulator.finish()["runs"][0]
    finally:
        proxy.close()
    assert report["exit_code"] == 1 and report["outcome"] == "fault"
    assert len(report["faults"]) == 1 and re.match("driver: GripperError: .*did not answer", report["faults"][0])
    assert run["late_cycles"] < 10  # the cycle kept the controller's 250 Hz: nothing waited on the silent gripper
    assert_braked_to_rest(report, run, tap)


STOP_FROM = re.compile(r"no target from the PC for (\d+) ms \(the EGM communication timeout is 100 ms\) with R moving "
                       r"at ([+-][\d.]+) deg/s")


def assert_stopped_by_the_controller(run: dict, tap: EgmTap, last_velocity: float) -> None:
    """The emulated controller stopped R on the PC's silence, as the timeout ran out, from ``last_velocity``, that
    of the last target deploy sent (mid-motion, within the limit; to within a cycle's acceleration, as the
    controller takes the newest of two targets that came in one of its cycles)."""
    found = STOP_FROM.search(run["stop"] or "")
    assert found, run
    assert 100 <= int(found[1]) < 160
    assert float(found[2]) == pytest.approx(run["end_velocity_deg_s"], abs=0.05)
    assert run["end_velocity_deg_s"] == pytest.approx(last_velocity, abs=ACCELERATION_STEP)
    assert tap.speed / 2 < abs(run["end_velocity_deg_s"]) <= SPEED * (1 + 1e-6)


@pytest.mark.slow
def test_a_deploy_stopped_for_300_ms_mid_motion_is_stopped_by_the_controller_and_never_streams_again(tapped):
    deploy: list[subprocess.Popen] = []

    def stall() -> None:
        deploy[0].send_signal(signal.SIGSTOP)
        time.sleep(0.3)
        deploy[0].send_signal(signal.SIGCONT)

    emulator, tap, pc_robot = tapped(SPEED / 2, stall)
    deploy.append(deploy_process(pc_robot))
    report = finished(deploy[0])
    run = emulator.finish()["runs"][0]
    assert report["exit_code"] == 1 and report["outcome"] == "fault"
    # deploy saw its own cycle run late, or the controller's stop, whichever it met first after the gap
    assert re.match(r"(loop|driver): (Stall|ControllerStopped)", report["faults"][0]), report["faults"]
    assert_stopped_by_the_controller(run, tap, tap.velocities()[-1])
    assert run["refused"] == 0 and tap.stream[-1][0] < tap.fired + 0.3  # no target after the gap


@pytest.mark.slow
def test_a_deploy_killed_mid_motion_is_stopped_by_the_controller_which_refuses_the_stream_after(tapped):
    deploy: list[subprocess.Popen] = []
    emulator, tap, pc_robot = tapped(SPEED / 2, lambda: deploy[0].kill())
    deploy.append(deploy_process(pc_robot))
    deploy[0].wait(60)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as pc:  # the killed deploy's port, to go on with its stream
        pc.bind(tap.pc)
        pc.settimeout(2.0)
        for _ in range(250):  # a second of messages at most: the controller reports the stop within its timeout
            if not (feedback := decode_robot(pc.recv(MAX_PACKET))).rapid_running:
                break
        assert not feedback.rapid_running, "the controller did not stop the robot"
        moved = feedback.planned.copy()
        moved[5] += 0.1
        last, last_velocity = tap.stream[-1][1], tap.velocities()[-1]
        pc.sendto(encode_sensor(last + 1, feedback.time_ms, moved), tap.pc_side.getsockname())  # its next target
    run = emulator.finish()["runs"][0]
    assert deploy[0].returncode == -signal.SIGKILL
    assert_stopped_by_the_controller(run, tap, last_velocity)
    assert run["refused"] == 1
