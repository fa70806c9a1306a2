"""The cell on an ABB robot as one driver: R over EGM, the finger over Modbus TCP, on loopback sockets."""

import dataclasses
import math
import socket
import threading
import time

import numpy as np
import pytest

from pivotctl.robots.abb_cell import AbbCell
from pivotctl.robots.driver import DriverFault
from pivotctl.robots.egm import LOCALHOST, ControllerStopped, EgmArm, EgmController, EgmEndpoint
from pivotctl.robots.gripper import GripperCommand, GripperServer, GripperStatus, ModbusGripper
from pivotctl.robots.limits import cell_limits
from pivotctl.scene import load_scene

SCENE = load_scene()
LIMITS = dataclasses.replace(cell_limits(SCENE), period=0.004)
TRAVEL = LIMITS.joints["finger"].upper
START = [0.0, 20.0, -10.0, 0.0, 45.0, 3.0]  # axis 6 (index 5) is R, at 3 deg


class Gripper:
    """A gripper that is activated and at once where it was asked to be."""

    def __init__(self) -> None:
        self.commands: list[GripperCommand] = []
        self.fault = 0
        self.answering = threading.Event()
        """Cleared: the gripper goes silent (its server holds each request unanswered)."""
        self.answering.set()

    def on_command(self, command: GripperCommand) -> None:
        self.commands.append(command)

    def status(self) -> GripperStatus:
        self.answering.wait(10)
        position = self.commands[-1].position if self.commands else 200
        return GripperStatus(activation=3, object=3, fault=self.fault, requested=position, position=position, current=0)


def stream(driver: AbbCell, setpoints) -> None:
    for setpoint in setpoints:
        driver.write(np.asarray(setpoint))
        driver.wait()


@pytest.fixture
def cell():
    model, endpoint = Gripper(), EgmEndpoint(LOCALHOST, 0)
    server = GripperServer(model, LOCALHOST, 0).start()
    controller = EgmController(endpoint.address, START)
    controller.start()
    driver = AbbCell(LIMITS, EgmArm(endpoint), ModbusGripper(TRAVEL, LOCALHOST, server.port))
    yield driver, controller, model
    model.answering.set()
    driver.close()
    controller.stop()
    server.stop()


def test_connect_reads_the_held_setpoints_of_both_joints(cell):
    driver, _, _ = cell
    state = driver.connect()
    assert state.commanded[0] == pytest.approx(math.radians(3.0))
    assert state.commanded[1] == pytest.approx(TRAVEL * 200 / 255) and state.position[1] == pytest.approx(TRAVEL * 200 / 255)


def test_a_stream_moves_r_on_its_axis_and_the_finger_through_the_gripper(cell):
    driver, controller, model = cell
    start = driver.connect()
    for i in range(100):
        r = start.commanded[0] + math.radians(0.1) * min(i, 50)
        driver.write(np.array([r, TRAVEL / 2]))
        driver.wait()
    state = driver.read()
    assert state.position[0] == pytest.approx(math.radians(8.0), abs=1e-6)
    assert controller.axes.targets[-1][:5].tolist() == START[:5]  # the other axes held
    assert state.position[1] == pytest.approx(TRAVEL * 128 / 255)
    assert len(model.commands) == 1  # the one stroke asked for, not one a cycle (and no activation: it was active)
    assert state.time == pytest.approx(len(controller.axes.targets) * 0.004, abs=0.05)


def test_a_setpoint_that_is_not_finite_is_a_fault(cell):
    driver, _, _ = cell
    driver.connect()
    with pytest.raises(DriverFault, match="not finite"):
        driver.write(np.array([math.nan, 0.0]))


def test_a_gripper_fault_is_raised_once_and_r_streams_on_so_that_the_loop_can_brake(cell):
    driver, controller, model = cell
    start = driver.connect()
    model.fault = 0x0A
    with pytest.raises(DriverFault, match="fault 0x0a"):  # within the next few cycles' status reads
        stream(driver, [start.commanded] * 50)
    asked = len(model.commands)
    for i in range(1, 30):  # R ramps on; the finger's requests no longer go to the failed gripper
        driver.write(start.commanded + [math.radians(0.1) * i, -TRAVEL / 100 * i])
        driver.wait()
    assert driver.read().position[0] == pytest.approx(start.commanded[0] + math.radians(2.9), abs=1e-6)
    assert len(model.commands) == asked and driver.read().position[1] == pytest.approx(start.position[1])


@pytest.mark.slow
def test_a_gripper_that_goes_silent_holds_up_no_cycle_is_one_fault_and_r_streams_on(cell):
    driver, controller, model = cell
    start = driver.connect()
    model.answering.clear()
    faults, cycles = [], []
    for i in range(1, 301):  # 1.2 s, past the gripper's 0.5 s timeout
        begin = time.perf_counter()
        try:
            driver.write(start.commanded + [math.radians(0.02) * i, -TRAVEL / 1000 * i])
            driver.wait()
        except DriverFault as exc:
            faults.append(str(exc))
        cycles.append(time.perf_counter() - begin)
    assert len(faults) == 1 and "did not answer" in faults[0]
    # a cycle and some scheduling (the slowest 20-40 ms), never the gripper's 500 ms timeout, which a cycle that
    # waited on the silent gripper would take whole; one stall of the machine (0.4 s once, on a loaded day) aside
    assert driver.gripper.timeout == 0.5 and sorted(cycles)[-2] < 0.1 and max(cycles) < 0.5
    assert driver.read().position[0] == pytest.approx(start.commanded[0] + math.radians(6.0), abs=1e-6)
    assert driver.read().position[1] == pytest.approx(start.position[1])  # the finger reads where it was measured


def test_the_cell_says_the_controllers_silence_and_counts_the_datagrams_it_ignored(cell):
    driver, controller, _ = cell
    start = driver.connect()
    assert driver.silence == driver.arm.silence == 0.1
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
        for _ in range(20):  # once connected to the controller, the endpoint's socket has the kernel drop these
            other.sendto(b"not egm", driver.arm.endpoint.address)
        for _ in range(5):  # from the controller's own address: read, ignored and counted
            controller._socket.sendto(b"not egm", driver.arm.endpoint.address)
        stream(driver, [start.commanded] * 20)
    assert driver.ignored_datagrams == 5


def test_a_controller_that_stopped_stays_stopped(cell):
    driver, controller, _ = cell
    start = driver.connect()
    controller.stop()
    with pytest.raises(ControllerStopped, match="stopped sending") as first:
        for _ in range(100):
            driver.write(start.commanded)
            driver.wait()
    for call in (lambda: driver.write(start.commanded), driver.wait):
        with pytest.raises(ControllerStopped) as again:
            call()
        assert again.value is first.value
