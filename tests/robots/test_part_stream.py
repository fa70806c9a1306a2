"""The part-angle stream: a documented UDP datagram, received in order, stale when the sender stops."""

import socket
import struct
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pivotctl.robots.part_stream import (
    FORMAT,
    LOCALHOST,
    MAX_READS,
    PartMessage,
    PartStreamError,
    UdpPartSensor,
    decode,
    encode,
)


@pytest.fixture
def stream():
    """A sensor on a free loopback port, and a socket that plays the camera."""
    sensor = UdpPartSensor(LOCALHOST, 0, max_age=0.2)
    camera = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield sensor, lambda message: camera.sendto(message if isinstance(message, bytes) else encode(message),
                                                 sensor.address)
    sensor.close()
    camera.close()


def test_a_reading_round_trips_in_33_bytes():
    message = PartMessage(sequence=41, stamp=12.004, angle=-17.25, velocity=3.5, held=True)
    data = encode(message)
    assert len(data) == FORMAT.size == 33 and data[:4] == b"PVA1"
    assert decode(data) == message


@pytest.mark.parametrize(("data", "message"), [
    (b"PVA1" + bytes(10), "of 14 bytes"),
    (b"XXXX" + encode(PartMessage(1, 0.0, 0.0, 0.0, True))[4:], "not a part-angle reading"),
    (struct.pack("!4sIdddB", b"PVA1", 1, 0.0, float("nan"), 0.0, 1), "out of range"),
    (struct.pack("!4sIdddB", b"PVA1", 1, 0.0, 0.0, 0.0, 7), "held 7"),
])
def test_a_malformed_datagram_is_refused(data, message):
    with pytest.raises(PartStreamError, match=message):
        decode(data)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64))
def test_any_datagram_is_a_reading_or_a_stream_error(data):
    try:
        decode(data)
    except PartStreamError:
        pass


def until_read(sensor: UdpPartSensor):
    assert sensor.wait(1.0)
    time.sleep(0.02)  # the later datagrams on their way
    return sensor.read()


def test_the_newest_reading_is_read_and_a_lost_one_is_skipped(stream):
    sensor, send = stream
    for sequence, angle in ((5, 1.0), (7, 3.0)):  # 6 lost on the way
        send(PartMessage(sequence, 0.0, angle, 0.0, True))
    assert until_read(sensor).angle == 3.0
    send(PartMessage(8, 0.0, 5.0, 0.0, False))
    time.sleep(0.02)
    reading = sensor.read()
    assert (reading.angle, reading.held) == (5.0, False)


def test_sequence_numbers_wrap(stream):
    sensor, send = stream
    for sequence, angle in ((2**32 - 1, 1.0), (0, 2.0)):
        send(PartMessage(sequence, 0.0, angle, 0.0, True))
    assert until_read(sensor).angle == 2.0


@pytest.mark.parametrize(("late", "what"), [(6, "out of order"), (7, "repeated"), (2**32 - 1, "far behind, wrapped")])
def test_a_reading_out_of_order_or_repeated_is_a_fault(stream, late, what):
    sensor, send = stream
    for sequence in (5, 7, late):
        send(PartMessage(sequence, 0.0, 1.0, 0.0, True))
    with pytest.raises(PartStreamError, match=f"out of order: sequence {late} came after 7"):
        until_read(sensor)


def test_a_read_never_waits_not_even_for_the_first_reading(stream):
    sensor, send = stream
    begin = time.perf_counter()
    with pytest.raises(PartStreamError, match=f"no part-angle reading received yet on {LOCALHOST}:"):
        sensor.read()
    assert time.perf_counter() - begin < 0.01  # far below the 200 ms the reading may be old
    assert not sensor.wait(0.05)  # waiting is the caller's, before the run
    send(PartMessage(1, 0.0, 1.0, 0.0, True))
    assert sensor.wait(1.0) and sensor.read().angle == 1.0


def test_a_flood_of_readings_is_taken_a_bounded_batch_per_read(stream):
    sensor, send = stream
    for sequence in range(1, 201):
        send(PartMessage(sequence, 0.0, float(sequence), 0.0, True))
    time.sleep(0.05)
    angles = [sensor.read().angle for _ in range(4)]
    assert angles == [float(MAX_READS * k) for k in range(1, 4)] + [200.0]


def test_a_stream_that_stops_goes_stale(stream):
    sensor, send = stream
    send(PartMessage(1, 0.0, 1.0, 0.0, True))
    until_read(sensor)
    time.sleep(0.25)
    with pytest.raises(PartStreamError, match="stale"):
        sensor.read()


def test_a_malformed_datagram_on_the_wire_is_a_fault(stream):
    sensor, send = stream
    send(b"hello")
    time.sleep(0.02)
    with pytest.raises(PartStreamError, match="of 5 bytes"):
        sensor.read()
