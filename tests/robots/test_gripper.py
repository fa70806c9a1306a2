"""The gripper over Modbus TCP: Robotiq's register map, activation, requests and status, over loopback."""

import threading
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from pivotctl.robots.gripper import (
    LOCALHOST,
    GripperCommand,
    GripperError,
    GripperLink,
    GripperServer,
    GripperStatus,
    ModbusGripper,
    to_position,
    to_stroke,
)

TRAVEL = 0.0025


class InstantGripper:
    """A gripper that activates after two status reads and is at once where it is asked to be."""

    def __init__(self) -> None:
        self.commands: list[GripperCommand] = []
        self.reads, self.fault = 0, 0

    def on_command(self, command: GripperCommand) -> None:
        self.commands.append(command)

    def status(self) -> GripperStatus:
        self.reads += 1
        last = self.commands[-1] if self.commands else GripperCommand(0, activate=False, go=False)
        activation = 0 if not last.activate else 3 if self.reads > 2 else 1
        return GripperStatus(activation=activation, object=3, fault=self.fault, requested=last.position,
                             position=last.position, current=12, go=last.go)


@pytest.fixture
def cell():
    model = InstantGripper()
    server = GripperServer(model, LOCALHOST, 0).start()
    gripper = ModbusGripper(TRAVEL, LOCALHOST, server.port)
    yield model, server, gripper
    gripper.close()
    server.stop()


@given(st.integers(0, 255), st.integers(0, 255), st.integers(0, 255), st.booleans(), st.booleans())
def test_a_command_round_trips_through_its_three_registers(position, speed, force, activate, go):
    command = GripperCommand(position, speed, force, activate, go)
    registers = command.to_registers()
    assert len(registers) == 3 and all(0 <= r <= 0xFFFF for r in registers)
    assert GripperCommand.from_registers(registers) == command


def test_the_registers_follow_robotiqs_byte_layout():
    assert GripperCommand(position=0xAB, speed=0x12, force=0x34).to_registers() == [0x0900, 0x00AB, 0x1234]
    status = GripperStatus(activation=3, object=3, fault=0x05, requested=0xAB, position=0xAA, current=0x0C)
    assert status.to_registers() == [0xF900, 0x05AB, 0xAA0C]
    assert GripperStatus.from_registers(status.to_registers()) == status


def test_strokes_map_onto_0_to_255():
    assert [to_position(s, TRAVEL) for s in (0.0, TRAVEL / 2, TRAVEL, 2 * TRAVEL, -1.0)] == [0, 128, 255, 255, 0]
    assert to_stroke(255, TRAVEL) == TRAVEL


def test_connect_activates_and_a_request_reaches_the_gripper(cell):
    model, _, gripper = cell
    assert gripper.connect().activated
    assert [c.activate for c in model.commands[:2]] == [False, True]
    before = len(model.commands)
    assert gripper.connect().activated and len(model.commands) == before  # an active gripper is not activated again
    gripper.speed, gripper.force = 100, 50
    gripper.command(TRAVEL / 2)
    assert model.commands[-1] == GripperCommand(position=128, speed=100, force=50)
    assert gripper.stroke() == pytest.approx(TRAVEL * 128 / 255)


def test_a_fault_the_gripper_reports_is_an_error(cell):
    model, _, gripper = cell
    gripper.connect()
    model.fault = 0x0B
    with pytest.raises(GripperError, match="reports fault 0x0b"):
        gripper.status()


def test_a_gripper_that_stops_answering_is_an_error(cell):
    _, server, gripper = cell
    gripper.connect()
    server.stop()
    with pytest.raises(GripperError):
        gripper.status()


def test_nothing_listening_is_one_error(cell):
    _, server, _ = cell
    port = server.port
    server.stop()
    with pytest.raises(GripperError, match=f"cannot reach the gripper at {LOCALHOST}:{port}; nothing listens there: "
                                           "to rehearse without a robot, start `pivotctl emulate egm` first"):
        ModbusGripper(TRAVEL, LOCALHOST, port).connect()


def test_an_unreachable_gripper_elsewhere_points_to_the_emulator_on_loopback(cell):
    """The emulator serves 127.0.0.1 only: for another address the hint asks for one on loopback."""
    _, server, _ = cell
    port = server.port
    server.stop()
    with pytest.raises(GripperError, match=rf"cannot reach the gripper at 127\.0\.0\.2:{port}; is it powered .* "
                                           r"`pivotctl emulate egm` and deploy with a robot file on 127\.0\.0\.1"):
        ModbusGripper(TRAVEL, "127.0.0.2", port).connect()


def test_a_port_in_use_is_one_error(cell):
    _, server, _ = cell
    with pytest.raises(GripperError, match=f"cannot serve the gripper on {LOCALHOST}:{server.port}"):
        GripperServer(InstantGripper(), LOCALHOST, server.port).start()


def test_the_link_posts_requests_and_reads_status_without_waiting_on_the_network(cell):
    model, _, gripper = cell
    link = GripperLink(gripper, max_age=0.5, poll=0.004).start(gripper.connect())
    try:
        link.request(TRAVEL / 4)
        link.request(TRAVEL / 2)  # replaces the first, if not yet written
        link.kick()
        assert link.settle(1.0)  # a round trip started after the kick has ended: the request is in, and read back
        assert link.stroke() == pytest.approx(TRAVEL * 128 / 255) and model.commands[-1].position == 128
        assert 128 not in [c.position for c in model.commands[:-1]]  # written once
    finally:
        link.close()


def test_a_link_whose_gripper_fell_silent_reports_its_age_without_blocking(cell):
    model, server, gripper = cell
    link = GripperLink(gripper, max_age=0.2, poll=0.004).start(gripper.connect())
    answering = threading.Event()
    try:
        model.status = lambda: answering.wait(10)  # the server now holds every read unanswered
        link.kick()
        settling = time.perf_counter()
        assert not link.settle(0.01) and time.perf_counter() - settling < 0.05  # the wait is the caller's bound
        begin, slowest = time.monotonic(), 0.0
        with pytest.raises(GripperError, match="did not answer"):
            while time.monotonic() - begin < 2.0:
                call = time.perf_counter()
                try:
                    link.status()
                finally:
                    slowest = max(slowest, time.perf_counter() - call)
                time.sleep(0.004)
        assert 0.15 < time.monotonic() - begin < 1.0 and slowest < 0.01
    finally:
        answering.set()
        link.close()
