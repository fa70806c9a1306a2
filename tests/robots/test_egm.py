"""ABB EGM messages and the PC's endpoint, over real UDP sockets on 127.0.0.1."""

import dataclasses
import math
import socket
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pivotctl.robots.driver import DriverFault
from pivotctl.robots.egm import (
    LOCALHOST,
    MAX_PACKET,
    MAX_READS,
    ControllerStopped,
    EgmArm,
    EgmAxis,
    EgmController,
    EgmEndpoint,
    EgmError,
    RobotFeedback,
    decode_robot,
    decode_sensor,
    encode_robot,
    encode_sensor,
)

FEEDBACK = RobotFeedback(sequence=7, time_ms=28, measured=np.array([0.0, 10.0, -5.0, 0.0, 30.0, 12.5]),
                         planned=np.array([0.0, 10.0, -5.0, 0.0, 30.5, 12.5]), motors_on=True, rapid_running=True)


@pytest.fixture
def link():
    """An endpoint on a free loopback port, and a socket that plays the controller."""
    endpoint = EgmEndpoint(LOCALHOST, 0)
    controller = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    controller.bind((LOCALHOST, 0))
    controller.settimeout(2.0)
    yield endpoint, controller
    endpoint.close()
    controller.close()


def same(a: RobotFeedback, b: RobotFeedback) -> bool:
    return (a.sequence, a.time_ms, a.motors_on, a.rapid_running) == (b.sequence, b.time_ms, b.motors_on, b.rapid_running) \
        and np.array_equal(a.measured, b.measured) and np.array_equal(a.planned, b.planned)


def test_a_robot_message_round_trips_with_its_header_joints_and_states():
    assert same(decode_robot(encode_robot(FEEDBACK)), FEEDBACK)
    stopped = RobotFeedback(1, 0, np.zeros(6), np.zeros(6), motors_on=False, rapid_running=False)
    assert same(decode_robot(encode_robot(stopped)), stopped)


def test_a_sensor_message_carries_its_sequence_and_joint_target():
    sequence, time_ms, joints = decode_sensor(encode_sensor(3, 12, [1.5, -2.0, 0.0, 0.0, 45.0, 0.0]))
    assert sequence == 3 and joints.tolist() == [1.5, -2.0, 0.0, 0.0, 45.0, 0.0]
    with pytest.raises(EgmError, match="not finite"):
        encode_sensor(4, 16, [0.0, float("nan")])


@pytest.mark.parametrize(("data", "message"), [
    (b"\xff\xff\xff", "not an EGM robot message"),
    (b"x" * (MAX_PACKET + 1), "at most"),
    (encode_sensor(1, 0, [0.0] * 6), "not of type DATA"),
    (encode_robot(RobotFeedback(1, 0, np.array([]), np.array([]), True, True)), "0 measured joints"),
    (encode_robot(RobotFeedback(1, 0, np.array([0.0, np.inf]), np.array([0.0, 0.0]), True, True)), "not finite"),
    (encode_robot(RobotFeedback(1, 0, np.zeros(6), np.zeros(5), True, True)), "6 measured joints and 5 planned"),
])
def test_a_malformed_robot_message_is_an_egm_error(data, message):
    with pytest.raises(EgmError, match=message):
        decode_robot(data)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_any_datagram_is_a_robot_message_or_an_egm_error_never_a_crash(data):
    try:
        decode_robot(data)
    except EgmError:
        pass


def test_the_endpoint_answers_each_message_at_the_address_it_came_from(link):
    endpoint, controller = link
    assert endpoint.address[0] == LOCALHOST
    with pytest.raises(EgmError, match="address is unknown"):
        endpoint.send([0.0] * 6, 0)
    for i in range(3):
        controller.sendto(encode_robot(RobotFeedback(10 + i, 4 * i, FEEDBACK.measured, FEEDBACK.planned, True, True)),
                          endpoint.address)
        received = endpoint.receive(timeout=1.0)
        assert received is not None and received.sequence == 10 + i
        endpoint.send([float(i)] * 6, 4 * i)
        sequence, _, joints = decode_sensor(controller.recvfrom(MAX_PACKET)[0])
        assert sequence == i + 1 and joints.tolist() == [float(i)] * 6


@pytest.mark.parametrize("late", [4, 5])
def test_a_message_out_of_order_or_repeated_is_an_egm_error(link, late):
    endpoint, controller = link
    def send(sequence: int) -> None:
        controller.sendto(encode_robot(RobotFeedback(sequence, 0, FEEDBACK.measured, FEEDBACK.planned, True, True)),
                          endpoint.address)
        time.sleep(0.01)

    send(5)
    assert endpoint.receive(1.0).sequence == 5
    send(late)
    with pytest.raises(EgmError, match=f"out of order: sequence {late} came after 5"):
        endpoint.receive(1.0)


def test_silence_is_no_message(link):
    endpoint, _ = link
    assert endpoint.receive(timeout=0.05) is None


def test_sequence_numbers_wrap_at_two_to_the_32(link):
    endpoint, controller = link
    for sequence in (2**32 - 1, 0):
        controller.sendto(encode_robot(RobotFeedback(sequence, 0, FEEDBACK.measured, FEEDBACK.planned, True, True)),
                          endpoint.address)
    time.sleep(0.01)
    assert endpoint.receive(1.0).sequence == 0 and endpoint.skipped == 1


def test_of_the_messages_queued_up_the_newest_is_taken(link):
    endpoint, controller = link
    for sequence in (1, 2, 3):
        controller.sendto(encode_robot(RobotFeedback(sequence, 4 * sequence, FEEDBACK.measured, FEEDBACK.planned,
                                                     True, True)), endpoint.address)
    time.sleep(0.01)
    assert endpoint.receive(1.0).time_ms == 12 and endpoint.skipped == 2
    assert endpoint.receive(timeout=0.02) is None


def test_a_malformed_datagram_on_the_wire_is_ignored_and_counted(link):
    endpoint, controller = link
    controller.sendto(b"\x08\x96\x01garbage", endpoint.address)
    controller.sendto(encode_robot(FEEDBACK), endpoint.address)
    time.sleep(0.01)
    assert endpoint.receive(timeout=1.0).sequence == FEEDBACK.sequence
    assert (endpoint.ignored, endpoint.skipped) == (1, 0)


def flood(endpoint: EgmEndpoint, count: int) -> None:
    """``count`` datagrams from another socket: well-formed robot messages, garbage and empty ones in turn."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
        other.bind((LOCALHOST, 0))
        for k in range(count):
            other.sendto([encode_robot(dataclasses.replace(FEEDBACK, sequence=100 + k)), b"\xff" * 40, b""][k % 3],
                         endpoint.address)


def test_a_flood_from_another_socket_neither_ends_the_wait_early_nor_hides_the_controller(link):
    endpoint, controller = link
    controller.sendto(encode_robot(FEEDBACK), endpoint.address)
    assert endpoint.receive(1.0).sequence == FEEDBACK.sequence  # the controller's address is known from here
    flood(endpoint, 200)
    begin = time.monotonic()
    assert endpoint.receive(timeout=0.05) is None  # nothing from the controller: the wait is the whole timeout
    # the socket is connected to the controller: the kernel discarded the flood, which was never read
    assert 0.05 <= time.monotonic() - begin < 0.5 and endpoint.ignored == 0
    flood(endpoint, 200)
    controller.sendto(encode_robot(dataclasses.replace(FEEDBACK, sequence=8)), endpoint.address)
    assert endpoint.receive(timeout=1.0).sequence == 8 and endpoint.ignored == 0


def test_after_the_controllers_message_a_flood_is_read_a_bounded_batch_per_cycle(link):
    """A flood that queued up behind the controller's first message, before the socket was connected to it."""
    endpoint, controller = link
    controller.sendto(encode_robot(FEEDBACK), endpoint.address)
    flood(endpoint, 200)
    controller.sendto(encode_robot(dataclasses.replace(FEEDBACK, sequence=8)), endpoint.address)
    time.sleep(0.05)
    assert endpoint.receive(1.0).sequence == FEEDBACK.sequence and endpoint.ignored == MAX_READS
    assert endpoint.receive(1.0).sequence == 8 and endpoint.ignored == 200  # the next cycle reads on


def test_a_port_in_use_is_one_clear_error(link):
    endpoint, _ = link
    with pytest.raises(EgmError, match=f"cannot listen for EGM on {LOCALHOST}:{endpoint.address[1]}"):
        EgmEndpoint(LOCALHOST, endpoint.address[1])


def Controller(pc: tuple[str, int], **options) -> EgmController:
    """A 250 Hz controller on loopback whose axes start at :data:`FEEDBACK`'s planned joints."""
    return EgmController(pc, FEEDBACK.planned, **options)


@pytest.fixture
def controlled(link):
    """The endpoint of ``link``, and an emulated controller streaming to it (stopped at the test's end)."""
    endpoint, _ = link
    controller = Controller(endpoint.address)
    controller.start()
    yield endpoint, controller
    controller.stop()


def stream(arm: EgmArm, cycles: int, r: float) -> None:
    for _ in range(cycles):
        arm.write(r)
        arm.wait()


def test_the_arm_streams_r_on_its_axis_and_holds_the_others(controlled):
    endpoint, controller = controlled
    arm = EgmArm(endpoint, EgmAxis(index=4, sign=-1.0, offset_deg=10.0))
    assert arm.connect(timeout=2.0) == pytest.approx(math.radians((30.5 - 10.0) / -1.0))
    stream(arm, 50, math.radians(5.0))
    assert controller.axes.targets[-1].tolist() == [0.0, 10.0, -5.0, 0.0, 10.0 - 5.0, 12.5]
    assert arm.measured() == pytest.approx(math.radians(5.0)) and arm.planned() == pytest.approx(math.radians(5.0))


@pytest.mark.slow
def test_lost_packets_hold_and_are_counted(link):
    endpoint, _ = link
    controller = Controller(endpoint.address, loss=0.05)
    controller.start()
    arm = EgmArm(endpoint)
    try:
        arm.connect(timeout=2.0)
        stream(arm, 250, 0.1)
        assert arm.lost > 0 and arm.measured() == pytest.approx(0.1)
    finally:
        controller.stop()


@pytest.mark.parametrize(("options", "message"), [
    ({"stop_after": 60}, "stopped sending"),
    ({"motors_off_after": 60}, "motors are off"),
])
def test_a_controller_that_stops_or_loses_its_motors_is_a_fault(link, options, message):
    endpoint, _ = link
    controller = Controller(endpoint.address, **options)
    controller.start()
    arm = EgmArm(endpoint)
    try:
        arm.connect(timeout=2.0)
        with pytest.raises(DriverFault, match=message):
            stream(arm, 500, 0.0)
    finally:
        controller.stop()


def test_silence_at_connect_is_one_fault(link):
    endpoint, _ = link
    with pytest.raises(DriverFault, match="no EGM message from the controller within 0.05 s"):
        EgmArm(endpoint).connect(timeout=0.05)


def test_a_message_from_another_address_than_the_controllers_is_ignored_and_counted(link):
    endpoint, controller = link
    controller.sendto(encode_robot(FEEDBACK), endpoint.address)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
        other.bind((LOCALHOST, 0))
        other.sendto(encode_robot(dataclasses.replace(FEEDBACK, sequence=8)), endpoint.address)
        time.sleep(0.01)
        assert endpoint.receive(1.0).sequence == FEEDBACK.sequence  # the other's, queued behind it, read and ignored
        assert endpoint.ignored == 1
        other.sendto(encode_robot(dataclasses.replace(FEEDBACK, sequence=9)), endpoint.address)
        assert endpoint.receive(0.05) is None and endpoint.ignored == 1  # one sent after: discarded by the kernel
    endpoint.send([0.0] * 6, 0)  # the answer still goes to the controller
    assert decode_sensor(controller.recvfrom(MAX_PACKET)[0])[0] == 1


def test_a_malformed_datagram_from_the_controllers_address_is_still_ignored_and_counted(link):
    endpoint, controller = link
    controller.sendto(encode_robot(FEEDBACK), endpoint.address)
    assert endpoint.receive(1.0).sequence == FEEDBACK.sequence
    controller.sendto(b"\x08\x96\x01garbage", endpoint.address)
    controller.sendto(encode_robot(dataclasses.replace(FEEDBACK, sequence=8)), endpoint.address)
    time.sleep(0.01)
    assert endpoint.receive(1.0).sequence == 8 and endpoint.ignored == 1


def test_a_controller_whose_port_closed_is_silence_and_a_refused_answer_is_sent_again(link):
    endpoint, controller = link
    controller.sendto(encode_robot(FEEDBACK), endpoint.address)
    assert endpoint.receive(1.0).sequence == FEEDBACK.sequence
    port = controller.getsockname()[1]
    controller.close()
    endpoint.send([0.0] * 6, 0)  # refused: the connected socket reports it at its next call
    time.sleep(0.01)
    assert endpoint.receive(0.05) is None  # no message, not an error
    endpoint.send([0.0] * 6, 0)  # refused again
    time.sleep(0.01)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as again:  # the controller back on its port
        again.bind((LOCALHOST, port))
        again.settimeout(1.0)
        endpoint.send([1.0] * 6, 4)  # fails with the refusal of the last, and is sent again
        assert decode_sensor(again.recv(MAX_PACKET))[0] == 3


def test_a_stream_goes_on_through_a_flood_of_foreign_datagrams(controlled):
    endpoint, controller = controlled
    arm = EgmArm(endpoint)
    arm.connect(timeout=2.0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as other:
        other.bind((LOCALHOST, 0))
        for k in range(200):
            other.sendto(b"\x08\x96\x01garbage" if k % 2 else encode_robot(FEEDBACK), endpoint.address)
            if k % 40 == 0:
                stream(arm, 5, 0.1 * k / 200)
    stream(arm, 50, 0.1)
    # the socket was connected to the controller at its first message: the kernel discarded the flood
    assert endpoint.ignored == 0 and arm.measured() == pytest.approx(0.1)


def test_the_arm_refuses_to_stream_unless_the_robot_is_at_the_pivoting_pose(controlled):
    endpoint, _ = controlled
    pose = list(FEEDBACK.planned)
    assert EgmArm(endpoint, pose=pose).connect(timeout=2.0) == pytest.approx(math.radians(12.5))
    pose[1] += 3.0
    with pytest.raises(DriverFault, match="axis 2 is at 10.00 deg, not the pivoting pose's 13.00 deg"):
        EgmArm(endpoint, pose=pose).connect(timeout=2.0)


def test_a_controller_whose_egm_motion_stopped_is_a_fault(link):
    endpoint, controller = link
    ended = dataclasses.replace(FEEDBACK, egm_running=False)
    assert decode_robot(encode_robot(ended)).egm_running is False
    controller.sendto(encode_robot(ended), endpoint.address)
    with pytest.raises(ControllerStopped, match="EGM motion has stopped"):
        EgmArm(endpoint).connect(timeout=1.0)


@pytest.mark.slow
def test_a_stream_goes_on_through_a_sustained_flood_at_the_controllers_pace(controlled, sustained_flood):
    endpoint, controller = controlled
    arm = EgmArm(endpoint)
    arm.connect(timeout=2.0)
    flood = sustained_flood(endpoint.address[1], seconds=2.0, count=1_000_000)
    flood.start()
    try:
        cycles = 0
        while flood.running() and cycles < 1000:  # 4 s of cycles at most
            stream(arm, 1, 0.1 * min(cycles, 250) / 250)
            cycles += 1
        sent = flood.sent()
    finally:
        flood.close()
    stream(arm, 25, 0.1)
    print(f"sustained flood: {sent} datagrams sent over {cycles} cycles, {endpoint.ignored} ignored, "
          f"{arm.lost} lost")
    assert sent >= 50_000 and cycles >= 100  # a flood, and a stream through it
    # no ControllerStopped: the kernel discarded the flood, which never crowded the controller out of the socket
    # (unfixed, 100 ms without a message came within the first half second); the core the flood keeps busy
    # costs late cycles, as any busy process does (0 to 12 in 500 measured, 6 to 29 with the flood; 61 in 250 on a
    # machine slowed by its neighbours to half the controller's pace): a share of them, never the stream
    assert arm.lost < cycles // 3 and endpoint.ignored == 0 and arm.measured() == pytest.approx(0.1)
