"""Robot limits: defaults from the cell, TOML overrides, and clear errors."""

import dataclasses
import math
from pathlib import Path

import pytest

from pivotctl.robots.limits import JOINTS, LimitsError, cell_limits, cycles_in_step, load_limits, policy_limits
from pivotctl.scene import load_scene

SCENE = load_scene()


def test_position_limits_default_to_the_cells_own_ranges():
    limits = cell_limits(SCENE)
    assert limits.period == 0.002 and tuple(limits.joints) == JOINTS
    assert limits.joints["R"].upper == pytest.approx(math.radians(SCENE.arm.joint_limit_deg))
    assert (limits.joints["finger"].lower, limits.joints["finger"].upper) == (0.0, SCENE.gripper.travel)


def test_a_file_overrides_only_the_values_it_names(tmp_path):
    path = tmp_path / "slow.toml"
    path.write_text("period = 0.01\n[R]\nmax_velocity = 2.0\n")
    limits = load_limits(path, SCENE)
    assert limits.period == 0.01 and limits.joints["R"].max_velocity == 2.0
    assert limits.joints["R"].max_jerk == cell_limits(SCENE).joints["R"].max_jerk
    assert cell_limits(SCENE, limits.to_dict()) == limits


@pytest.mark.parametrize(("text", "message"), [
    ("period = ", "malformed TOML"),
    ("speed = 1", "unknown key speed"),
    ("[R]\nmax_speed = 1", "unknown key R.max_speed"),
    ("[R]\nmax_jerk = -5", r"R.max_jerk in .* must be between 0.01 and 1e\+07, got -5"),
    ("[finger]\nmax_velocity = inf", "finger.max_velocity in .* must be a finite number"),
    ("[R]\nlower = -1e300", "R.lower in .* must be between -6.28319 and 6.28319"),
    ("R = 5", r"\[R\] in .* must be a table"),
    ("[finger]\nlower = 0.003", "finger.lower must be below"),
    ("[R]\nmax_velocity = 'fast'", "must be a finite number"),
    ("period = 0.003", "whole multiple of the physics step"),
    ("period = 0.02", "at most the control step"),
])
def test_bad_limits_are_refused_naming_the_problem(tmp_path, text, message):
    path = tmp_path / "robot.toml"
    path.write_text(text)
    with pytest.raises(LimitsError, match=message):
        load_limits(path, SCENE)


def test_a_missing_file_is_refused():
    with pytest.raises(LimitsError, match="does not exist"):
        load_limits("nope.toml", SCENE)


def test_the_documented_example_file_spells_out_the_built_in_limits():
    example = Path(__file__).resolve().parents[2] / "examples" / "robot.toml"
    built_in, written = cell_limits(SCENE), load_limits(example, SCENE)
    assert written.period == built_in.period
    for joint in JOINTS:
        ours, theirs = written.joints[joint], built_in.joints[joint]
        assert dataclasses.astuple(ours) == dataclasses.astuple(theirs), joint  # exactly: a policy's contract
        # compares its limits with the robot file's, and one a hair tighter than the built-in is refused


@pytest.mark.parametrize(("period", "cycles"), [(0.002, [5, 5, 5, 5]), (0.004, [3, 2, 3, 2]), (0.01, [1, 1, 1, 1]),
                                                (0.003, [4, 3, 3, 4])])
def test_the_policy_acts_on_the_first_cycle_at_or_after_each_control_step(period, cycles):
    assert [cycles_in_step(step, period, 0.01) for step in range(4)] == cycles
    steps = 1000
    assert sum(cycles_in_step(step, period, 0.01) for step in range(steps)) == math.ceil(steps * 0.01 / period - 1e-9)


def test_egms_250_hz_is_a_period_the_cell_takes(tmp_path):
    path = tmp_path / "egm.toml"
    path.write_text("period = 0.004\n")
    assert load_limits(path, SCENE).period == 0.004


def test_a_policy_trained_tighter_streams_within_its_own_tighter_limits():
    contract = cell_limits(SCENE).to_dict()
    contract["R"] |= {"max_velocity": 2.0, "upper": 0.5}
    limits = policy_limits(None, SCENE, contract)
    assert limits.joints["R"].max_velocity == 2.0 and limits.joints["R"].upper == 0.5
    assert limits.joints["R"].max_jerk == cell_limits(SCENE).joints["R"].max_jerk


@pytest.mark.parametrize(("joint", "key", "value"), [("R", "max_velocity", 1000.0), ("finger", "max_jerk", 1e4),
                                                     ("R", "lower", -1.0), ("finger", "upper", 0.01)])
def test_a_policy_never_loosens_the_robots_limits(tmp_path, joint, key, value):
    contract = cell_limits(SCENE).to_dict()
    contract[joint][key] = value
    robot = tmp_path / "robot.toml"
    robot.write_text("period = 0.004\n")
    for path, egm in ((None, False), (robot, False), (None, True), (robot, True)):
        with pytest.raises(LimitsError, match=f"claims {joint}.{key} = {value:g} .*looser than the robot's"):
            policy_limits(path, SCENE, contract, egm=egm)


def test_the_robot_file_bounds_a_policy_and_the_period_is_the_robots(tmp_path):
    robot = tmp_path / "robot.toml"
    robot.write_text("period = 0.004\n[R]\nmax_velocity = 2.0\n")
    trained = cell_limits(SCENE, {"R": {"max_velocity": 1.5}}).to_dict()
    assert policy_limits(robot, SCENE, trained).joints["R"].max_velocity == 1.5
    assert policy_limits(robot, SCENE, trained).period == 0.004
    assert policy_limits(None, SCENE, cell_limits(SCENE, {"period": 0.01}).to_dict()).period == 0.01  # the mock
    assert policy_limits(None, SCENE, cell_limits(SCENE, {"period": 0.002}).to_dict(), egm=True).period == 0.004
    assert policy_limits(None, SCENE, None) == cell_limits(SCENE)
    with pytest.raises(LimitsError, match="R.max_velocity = 3.14159 rad/s, looser than the robot's 2"):
        policy_limits(robot, SCENE, cell_limits(SCENE).to_dict())
