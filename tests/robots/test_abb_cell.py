"""The cell on an ABB robot as one driver: R over EGM, the finger over Modbus TCP, on loopback sockets."""

import dataclasses
import math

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

    def on_command(self, command: GripperCommand) -> None:
        self.commands.append(command)

    def status(self) -> GripperStatus:
        position = self.commands[-1].position if self.commands else 200
        return GripperStatus(activation=3, object=3, fault=self.fault, requested=position, position=position, current=0)


@pytest.fixture
def cell():
    model, endpoint = Gripper(), EgmEndpoint(LOCALHOST, 0)
    server = GripperServer(model, LOCALHOST, 0).start()
    controller = EgmController(endpoint.address, START)
    controller.start()
    driver = AbbCell(LIMITS, EgmArm(endpoint), ModbusGripper(TRAVEL, LOCALHOST, server.port))
    yield driver, controller, model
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
    driver.write(start.commanded)
    with pytest.raises(DriverFault, match="fault 0x0a"):
        driver.wait()
    asked = len(model.commands)
    for i in range(1, 30):  # R ramps on; the finger's requests no longer go to the failed gripper
        driver.write(start.commanded + [math.radians(0.1) * i, -TRAVEL / 100 * i])
        driver.wait()
    assert driver.read().position[0] == pytest.approx(start.commanded[0] + math.radians(2.9), abs=1e-6)
    assert len(model.commands) == asked and driver.read().position[1] == pytest.approx(start.position[1])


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
