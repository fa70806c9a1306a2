"""A robot file's connection tables: where the real cell's arm, gripper and part sensor are."""

import tomllib
from pathlib import Path

import pytest

from pivotctl.robots.connections import (
    DEFAULT_POSE,
    Connections,
    ConnectionsError,
    check_timing,
    connections_from,
    load_connections,
)
from pivotctl.robots.limits import LimitsError, egm_limits, load_limits
from pivotctl.scene import load_scene

SCENE = load_scene()


def test_without_a_file_every_connection_is_on_loopback_at_the_emulators_ports():
    connections = load_connections(None)
    assert connections.addresses() == {"egm": "127.0.0.1:6510", "gripper": "127.0.0.1:5020",
                                       "part_sensor": "127.0.0.1:6520"}
    assert connections.pose() == DEFAULT_POSE and connections.egm.axis == 6


def test_a_file_sets_the_axis_its_mapping_and_the_pose(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text('period = 0.004\n[R]\nmax_velocity = 2.0\n'
                    '[egm]\nhost = "192.168.125.100"\nport = 6511\naxis = 4\nsign = -1\noffset_deg = 10.0\n'
                    'pose_deg = [0, 20, -10, 10, 45, 0]\n[gripper]\nport = 502\nspeed = 128\n'
                    '[part_sensor]\nmax_age_ms = 20\n')
    connections = load_connections(path)
    assert (connections.egm.host, connections.egm.port, connections.egm.axis) == ("192.168.125.100", 6511, 4)
    assert (connections.egm.sign, connections.egm.offset_deg) == (-1.0, 10.0)
    assert connections.pose() == (0.0, 20.0, -10.0, 10.0, 45.0, 0.0)
    assert (connections.gripper.port, connections.gripper.speed, connections.part_sensor.max_age_ms) == (502, 128, 20.0)
    limits = load_limits(path, SCENE)  # the limits read the same file and leave the tables to the connections
    assert limits.period == 0.004 and limits.joints["R"].max_velocity == 2.0


def test_without_a_pose_the_default_one_puts_r_at_its_offset():
    connections = connections_from({"egm": {"axis": 4, "offset_deg": 15.0}})
    assert connections.pose() == (0.0, 0.0, 0.0, 15.0, 90.0, 0.0)


@pytest.mark.parametrize(("tables", "message"), [
    ({"egm": {"host": "localhost"}}, "egm.host .* must be an IPv4 address"),
    ({"egm": {"host": 127}}, "egm.host .* must be a string, got 127"),
    ({"egm": {"port": 0}}, "egm.port .* must be between 1 and 65535, got 0"),
    ({"egm": {"port": 70000}}, "egm.port .* must be between 1 and 65535, got 70000"),
    ({"egm": {"port": 6510.5}}, "egm.port .* must be a whole number"),
    ({"egm": {"port": True}}, "egm.port .* must be a whole number"),
    ({"egm": {"axis": 13}}, "egm.axis .* must be between 1 and 12, got 13"),
    ({"egm": {"sign": 0.5}}, "egm.sign .* must be 1 or -1"),
    ({"egm": {"offset_deg": float("nan")}}, "egm.offset_deg .* must be a finite number"),
    ({"egm": {"pose_deg": [0, 0, 0]}}, "egm.pose_deg .* has 3 axes; egm.axis 6 is not one"),
    ({"egm": {"pose_deg": []}}, "egm.pose_deg .* must list at least 1"),
    ({"egm": {"pose_deg": list(range(13))}}, "egm.pose_deg .* must list at most 12"),
    ({"egm": {"pose_deg": 90}}, "egm.pose_deg .* must be a list"),
    ({"egm": {"pose_deg": [0, 0, 0, 0, 0, "x"]}}, r"egm.pose_deg\[5\] .* must be a finite number, got 'x'"),
    ({"egm": {"silence_ms": 1}}, "egm.silence_ms .* must be between 8 and 1000, got 1"),
    ({"egm": {"axes": 6}}, "unknown key egm.axes"),
    ({"egm": 6510}, r"\[egm\] .* must be a table"),
    ({"gripper": {"speed": 256}}, "gripper.speed .* must be between 0 and 255, got 256"),
    ({"gripper": {"device_id": 300}}, "gripper.device_id .* must be between 0 and 247, got 300"),
    ({"gripper": {"timeout_ms": float("inf")}}, "gripper.timeout_ms .* must be a finite number"),
    ({"part_sensor": {"max_age_ms": 0}}, "part_sensor.max_age_ms .* must be between 1 and 1000, got 0"),
    ({"part_sensor": {"port": 10**400}}, "part_sensor.port .* must be between 1 and 65535"),
    ({"part_sensor": {"max_age_ms": 10**400}}, "part_sensor.max_age_ms .* must be a finite number"),
])
def test_bad_connections_are_refused_naming_the_key(tables, message):
    with pytest.raises(ConnectionsError, match=message):
        connections_from(tables, "robot.toml")


def test_egm_runs_at_250_hz_unless_the_file_sets_a_multiple_of_4_ms(tmp_path):
    assert egm_limits(None, SCENE).period == 0.004
    assert egm_limits(None, SCENE, {"period": 0.002, "R": {"max_velocity": 2.0}}).joints["R"].max_velocity == 2.0
    path = tmp_path / "robot.toml"
    path.write_text("period = 0.008\n")
    assert egm_limits(path, SCENE).period == 0.008
    path.write_text("period = 0.002\n")
    with pytest.raises(ConnectionsError, match="EGM's cycle is a multiple of 4 ms; period in .* is 0.002"):
        egm_limits(path, SCENE)


def test_an_unknown_table_is_still_refused_by_the_limits(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text("[egm]\nport = 6510\n[camera]\nport = 1\n")
    with pytest.raises(LimitsError, match="unknown key camera"):
        load_limits(path, SCENE)
    assert load_connections(path) == Connections(egm=connections_from({"egm": {"port": 6510}}).egm)


def test_the_documented_example_file_spells_out_the_defaults():
    path = Path(__file__).parents[2] / "examples" / "robot-egm.toml"
    assert load_connections(path) == Connections()
    assert egm_limits(path, SCENE) == egm_limits(None, SCENE)
    assert set(tomllib.loads(path.read_text())) == {"period", "egm", "gripper", "part_sensor"}


@pytest.mark.parametrize(("tables", "message"), [
    ({"egm": {"silence_ms": 9}}, "egm.silence_ms .* at least 2.5 cycles \\(10 ms at the 4 ms cycle\\), got 9"),
    ({"part_sensor": {"max_age_ms": 5}}, "part_sensor.max_age_ms .* at least 2.5 cycles"),
])
def test_the_silence_and_the_readings_age_must_span_a_lost_datagram(tables, message):
    check_timing(connections_from({}), 0.004)
    with pytest.raises(ConnectionsError, match=message):
        check_timing(connections_from(tables), 0.004)
