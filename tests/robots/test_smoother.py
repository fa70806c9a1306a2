"""The ruckig smoother: whatever the policy asks, the setpoints stay within the robot's limits."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pivotctl.robots.limits import JOINTS, JointLimits, RobotLimits, cell_limits
from pivotctl.robots.smoother import Smoother, SmootherError
from pivotctl.scene import load_scene

LIMITS = cell_limits(load_scene())
CYCLES_PER_TARGET = 5
TOLERANCE = 1e-6
"""Relative slack on the finite-difference checks: ruckig meets its limits to rounding (about 1e-11)."""

LOWER, UPPER = LIMITS.array("lower"), LIMITS.array("upper")
wild = st.floats(allow_nan=True, allow_infinity=True, width=64)
in_reach = st.tuples(*(st.floats(float(lo - (hi - lo) / 2), float(hi + (hi - lo) / 2))
                       for lo, hi in zip(LOWER, UPPER, strict=True)))
targets = st.lists(st.one_of(in_reach.map(np.array), st.tuples(wild, wild).map(np.array),
                             st.sampled_from([LOWER - 1.0, UPPER + 1.0, np.array([math.nan, 0.001])])),
                   min_size=1, max_size=40)


def stream(smoother: Smoother, start: np.ndarray, policy_targets: list[np.ndarray]) -> np.ndarray:
    """The setpoints a driver receives: the start position, then one per cycle."""
    smoother.reset(start)
    sent = [start]
    for target in policy_targets:
        smoother.set_target(target)
        sent += [smoother.update() for _ in range(CYCLES_PER_TARGET)]
    return np.array(sent)


@settings(max_examples=150, deadline=None)
@given(policy_targets=targets, start=st.tuples(st.floats(-0.6, 0.6), st.floats(0.0, 0.0025)).map(np.array))
def test_the_setpoint_stream_never_exceeds_the_limits(policy_targets, start):
    sent = stream(Smoother(LIMITS), start, policy_targets)
    assert np.isfinite(sent).all()
    assert (sent >= LOWER).all() and (sent <= UPPER).all()
    dt = LIMITS.period
    for order, name in ((1, "max_velocity"), (2, "max_acceleration"), (3, "max_jerk")):
        peak = np.abs(np.diff(sent, order, axis=0) / dt**order).max(axis=0) if len(sent) > order else np.zeros(2)
        assert (peak <= LIMITS.array(name) * (1 + TOLERANCE)).all(), (name, peak)


def test_a_reachable_target_is_reached_and_held():
    smoother = Smoother(LIMITS)
    sent = stream(smoother, np.array([0.0, 0.002]), [np.array([0.5, 0.0005])] * 100)
    assert sent[-1] == pytest.approx([0.5, 0.0005]) and smoother.at_rest


def test_targets_beyond_the_joint_limits_are_clamped_with_a_margin_and_reported():
    smoother = Smoother(LIMITS, margin=0.01)
    smoother.reset(np.array([0.0, 0.001]))
    note = smoother.set_target(np.array([2.0, 0.001]))
    assert "clamped" in note and smoother.clamped == 1
    for _ in range(500):
        last = smoother.update()
    span = UPPER[0] - LOWER[0]
    assert last[0] == pytest.approx(UPPER[0] - 0.01 * span)


def test_a_nan_target_is_rejected_and_the_setpoints_brake_to_a_stand_still():
    smoother = Smoother(LIMITS)
    smoother.reset(np.array([0.0, 0.001]))
    smoother.set_target(np.array([0.6, 0.001]))
    for _ in range(50):
        smoother.update()
    moving = smoother.position
    note = smoother.set_target(np.array([math.nan, 0.001]))
    assert "rejected" in note and smoother.holding and smoother.rejected == 1
    for _ in range(200):
        last = smoother.update()
    assert smoother.at_rest and np.isfinite(last).all()
    assert moving[0] < last[0] < 0.6  # stopped on the way, short of the old target


def test_a_ruckig_failure_raises_instead_of_streaming():
    broken = dict(LIMITS.joints) | {"R": JointLimits(-0.7, 0.7, max_velocity=-1.0, max_acceleration=40.0, max_jerk=2000.0)}
    smoother = Smoother(RobotLimits(period=LIMITS.period, joints=broken))
    smoother.reset(np.array([0.0, 0.001]))
    smoother.set_target(np.array([0.3, 0.001]))
    with pytest.raises(SmootherError, match="ruckig"):
        smoother.update()


def test_it_refuses_to_start_from_a_non_finite_measurement():
    with pytest.raises(SmootherError, match="cannot start"):
        Smoother(LIMITS).reset(np.array([math.nan, 0.0]))


def test_joint_order_is_the_drivers():
    assert JOINTS == ("R", "finger")


def test_a_target_ruckig_fails_on_is_moved_by_a_hair_and_reached():
    # From rest, a move of exactly 2 a^3 / j^2 (0.4 mm at the finger's 2 m/s^2 and 200 m/s^3) trips ruckig 0.19's
    # profile search; training met this case with clamped targets.
    smoother = Smoother(LIMITS)
    smoother.reset(np.array([0.0, 0.0004125000000000001]))
    smoother.set_target(np.array([0.0, 1.25e-05]))
    for _ in range(100):
        last = smoother.update()
    assert smoother.nudged == 1 and last[1] == pytest.approx(1.25e-05, abs=1e-9)
