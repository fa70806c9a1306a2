"""The emulated ABB cell, served in this process and driven through the real driver over loopback sockets.

``tests/pivotctl/test_deploy_egm.py`` runs it in a process of its own under ``pivotctl deploy``.
"""

import math
import os
import re
import signal
import threading
import time

import numpy as np
import pytest

from pivotctl.robots.abb_cell import open_abb_cell
from pivotctl.robots.connections import connections_from
from pivotctl.robots.driver import DriverFault
from pivotctl.robots.egm import EgmController
from pivotctl.robots.emulator import END_SILENCE_S, EmulatedCell, EmulatorError, check_loopback, serve
from pivotctl.robots.limits import egm_limits
from pivotctl.scene import load_scene

SCENE = load_scene()
LIMITS = egm_limits(None, SCENE)


@pytest.fixture
def emulated(cell_ports):
    """Serve an emulated cell in a thread; yield a function that opens the PC's side with its own egm settings."""
    tables = cell_ports
    cell = EmulatedCell(SCENE, "1", "mujoco", LIMITS, connections_from(tables), seed=3)
    done = threading.Event()
    server = threading.Thread(target=serve, args=(cell, connections_from(tables), False, 0.0, 0.0, 0, done.is_set))
    opened = []

    def open_pc(**egm):
        driver, sensor = open_abb_cell(connections_from(tables | {"egm": tables["egm"] | egm}), LIMITS)
        opened.append((driver, sensor))
        if not server.is_alive():
            server.start()
            assert until(lambda: cell.controller is not None)  # the gripper is served once the controller exists
        return driver, sensor

    yield cell, open_pc
    for driver, sensor in opened:
        driver.close()
        sensor.close()
    done.set()
    if server.is_alive():
        server.join(5)


def stream(driver, setpoints) -> None:
    for setpoint in setpoints:
        driver.write(np.asarray(setpoint))
        driver.wait()


def until(condition, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


def test_a_run_begins_with_the_first_target_and_ends_when_the_pc_falls_silent(emulated):
    cell, open_pc = emulated
    driver, sensor = open_pc()
    start = driver.connect()
    assert start.commanded[1] == pytest.approx(LIMITS.joints["finger"].upper)  # the part held, the grip closed
    ramp = [start.commanded + [math.radians(0.05) * k, 0.0] for k in range(1, 101)]
    stream(driver, ramp + ramp[-1:] * 50)
    assert driver.read().position[0] == pytest.approx(ramp[-1][0], abs=math.radians(0.5))
    assert sensor.read().held
    assert until(lambda: len(cell.runs) == 1)  # the PC went quiet: the watchdog ends the run
    run = cell.runs[0]
    assert (run.run, run.seed, run.stop, run.held) == (1, 3, None, True)
    assert 149 <= run.cycles <= 151 and run.late_cycles <= 1 and run.round_trip_ms["median"] > 0
    assert until(lambda: cell.current.seed == 4)  # the next run holds a fresh part, perturbed by the next seed


def test_a_target_that_moves_a_held_axis_stops_the_robot_and_rapid(emulated):
    cell, open_pc = emulated
    driver, _ = open_pc(axis=5)  # the PC streams axis 5 as R; the emulated cell's R is axis 6
    start = driver.connect()
    with pytest.raises(DriverFault, match="RAPID program has stopped"):
        stream(driver, [start.commanded + [math.radians(0.1) * k, 0.0] for k in range(1, 50)])
    driver.close()
    assert until(lambda: len(cell.runs) == 1)
    assert cell.runs[0].stop == "the target moves axis 5, which the cell holds at 90 deg"


def test_a_jump_beyond_the_velocity_limit_stops_the_robot(emulated):
    cell, open_pc = emulated
    driver, _ = open_pc()
    start = driver.connect()
    with pytest.raises(DriverFault, match="RAPID program has stopped"):
        stream(driver, [start.commanded + [0.1, 0.0]] * 5)  # 0.1 rad in 4 ms: 25 rad/s
    driver.close()
    assert until(lambda: len(cell.runs) == 1)
    assert "joint R first setpoint is 0.1 from the held setpoint" in cell.runs[0].stop


def test_opening_the_gripper_drops_the_part(emulated):
    _, open_pc = emulated
    driver, sensor = open_pc()
    start = driver.connect()
    stream(driver, [[start.commanded[0], max(start.commanded[1] - 1e-4 * k, 0.0)] for k in range(1, 150)])
    assert driver.read().position[1] < 0.2 * LIMITS.joints["finger"].upper
    assert until(lambda: not sensor.read().held, timeout=1.0)


def test_the_emulator_plays_the_cell_on_loopback_only():
    with pytest.raises(EmulatorError, match=r"127.0.0.1 only; the robot file's \[gripper\] host is 192.168.125.1"):
        check_loopback(connections_from({"gripper": {"host": "192.168.125.1"}}))


@pytest.fixture
def cell(cell_ports):
    """An emulated cell driven by hand: its cycles and the PC's targets called directly, no controller."""
    emulated = EmulatedCell(SCENE, "1", "mujoco", LIMITS, connections_from(cell_ports), seed=0)
    yield emulated
    emulated.close()


def ramp(cell: EmulatedCell, steps: int, per_step_deg: float, first_sequence: int = 1) -> float:
    """Targets of R moving ``per_step_deg`` a cycle from where the robot holds it; the last R, deg."""
    measured, planned, _ = cell.cycle()
    r = planned[5]
    for k in range(steps):
        r += per_step_deg
        cell.target(np.concatenate([planned[:5], [r]]), first_sequence + k)
        cell.cycle()
    return r


STEP_DEG = math.degrees(LIMITS.joints["R"].max_velocity * LIMITS.period)


def test_a_target_after_a_lost_one_may_move_as_far_as_the_pcs_stream_did(cell):
    r = ramp(cell, 20, 0.9 * STEP_DEG)
    _, planned, _ = cell.cycle()  # sequence 21 lost on the way: a cycle without a target
    cell.target(np.concatenate([planned[:5], [r + 2 * 0.9 * STEP_DEG]]), 22)
    assert cell.cycle()[2] and cell.robot.fault is None


def test_a_leap_in_the_pcs_sequence_numbers_does_not_widen_the_velocity_limit(cell):
    r = ramp(cell, 20, 0.5 * STEP_DEG)
    cell.target(np.concatenate([cell.pose[:5], [r + 20.0]]), 1000)
    assert not cell.cycle()[2]  # RAPID stopped
    assert "joint R setpoint jumps" in cell.robot.fault


def test_a_new_stream_before_the_silence_ends_the_run_and_goes_on_with_the_same_cell(cell):
    r = ramp(cell, 20, 0.5 * STEP_DEG)
    plant = cell.robot
    ramp(cell, 10, -0.5 * STEP_DEG)  # the next deploy: its sequence numbers start at 1 again
    assert [run.cycles for run in cell.runs] == [20] and cell.current.continued
    assert cell.robot is plant and cell.robot.fault is None
    assert cell.robot.read().commanded[0] == pytest.approx(math.radians(r - 5 * STEP_DEG))


def test_a_pc_silent_past_the_timeout_while_r_moves_is_stopped_there_and_its_stream_refused(cell):
    r = ramp(cell, 20, 0.5 * STEP_DEG)
    time.sleep(cell.silence + 0.01)  # the PC stalls (SIGSTOP) or was killed mid-motion
    assert not cell.cycle()[2] and cell.robot.stopped  # the controller stopped the robot and reports RAPID stopped
    held = cell.cycle()[1][5]  # where R's servo stopped it
    speed = math.degrees(0.5 * LIMITS.joints["R"].max_velocity)
    assert re.search(rf"no target from the PC for \d+ ms \(the EGM communication timeout is 100 ms\) with R moving "
                     rf"at \+{speed:.1f} deg/s", cell.robot.fault)
    cell.target(np.concatenate([cell.pose[:5], [r + 0.5 * STEP_DEG]]), 21)  # the stream resumes where it left off
    assert cell.cycle()[1][5] == held  # refused: R holds
    time.sleep(END_SILENCE_S)
    cell.cycle()
    run = cell.runs[0]
    assert run.refused == 1 and run.end_velocity_deg_s == pytest.approx(speed) and "R moving" in run.stop
    assert cell.current.seed == 1 and cell.cycle()[2]  # the next run: a fresh part, RAPID running


def test_a_stream_that_came_to_rest_ends_its_session_quietly_and_only_a_new_stream_starts_another(cell):
    r = ramp(cell, 20, 0.5 * STEP_DEG)
    cell.target(np.concatenate([cell.pose[:5], [r]]), 21)  # R at rest: the brake's last setpoint
    cell.cycle()
    time.sleep(cell.silence + 0.01)
    assert cell.cycle()[2] and not cell.robot.stopped  # a stream that ended, not a stop
    ramp(cell, 10, 0.5 * STEP_DEG, first_sequence=1)  # the next deploy: its sequence numbers start again
    assert cell.current.continued and cell.current.refused == 0 and cell.robot.fault is None
    time.sleep(cell.silence + 0.01)
    cell.cycle()  # this session too ends: R moved, and is stopped
    cell.target(np.concatenate([cell.pose[:5], [r + 6 * STEP_DEG]]), 11)
    assert not cell.cycle()[2] and cell.current.refused == 1


def test_a_target_after_a_quiet_end_continuing_that_stream_is_refused_and_stops_the_robot(cell):
    r = ramp(cell, 20, 0.5 * STEP_DEG)
    cell.target(np.concatenate([cell.pose[:5], [r]]), 21)
    cell.cycle()
    time.sleep(cell.silence + 0.01)
    held = cell.cycle()[1][5]
    cell.target(np.concatenate([cell.pose[:5], [r + 0.5 * STEP_DEG]]), 22)
    _, planned, running = cell.cycle()
    assert not running and cell.current.refused == 1 and planned[5] <= held  # not followed: R stops where it is
    assert "a target after the EGM session ended on the PC's silence" in cell.robot.fault


def test_a_new_stream_after_a_stop_on_silence_starts_a_session_of_its_own(cell):
    ramp(cell, 20, 0.5 * STEP_DEG)
    time.sleep(cell.silence + 0.01)
    assert not cell.cycle()[2]  # stopped mid-motion
    r = ramp(cell, 10, 0.5 * STEP_DEG, first_sequence=1)  # a deploy that had connected before the stop
    assert "R moving" in cell.runs[0].stop and cell.current.continued
    assert cell.robot.fault is None and cell.current.refused == 0
    assert cell.cycle()[1][5] == pytest.approx(r, abs=1e-6)  # followed, from where the stop held R



def test_ctrl_c_ends_the_controllers_thread_before_serve_returns(cell_ports, monkeypatch):
    """A Ctrl-C (here in pytest's main thread) stops the controller's thread and waits for it, as does a second
    Ctrl-C pressed during that stop: a thread left stepping the plant as the interpreter exits crashes it."""
    cell = EmulatedCell(SCENE, "1", "mujoco", LIMITS, connections_from(cell_ports), seed=3)
    stop = EgmController.stop

    def pressed_again(controller: EgmController) -> None:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        stop(controller)

    monkeypatch.setattr(EgmController, "stop", pressed_again)
    press = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT))
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # Python's Ctrl-C, whatever ran before
    give_up = time.monotonic() + 10
    try:
        with pytest.raises(KeyboardInterrupt):
            serve(cell, connections_from(cell_ports), False, 0.0, 0.0, 0, lambda: time.monotonic() > give_up,
                  on_ready=press.start)
    finally:
        signal.signal(signal.SIGINT, previous)
    press.join()
    assert [thread.name for thread in threading.enumerate() if thread.name in ("egm-controller", "gripper-server")] == []
