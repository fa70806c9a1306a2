"""The task rules against the paper's equations (2)-(4) and the text of section 3."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pivotctl import rules
from pivotctl.backends.base import State
from pivotctl.scene import load_scene


@pytest.mark.parametrize(("target", "band"), [
    (0.0, 0.3), (6.0, 6 / 7 + 0.3), (-6.0, 6 / 7 + 0.3), (21.0, 3.0), (-21.0, 3.0), (40.0, 3.0), (-40.0, 3.0),
    (3.5, 0.8), (7.0, 1.0), (-14.0, 2.0),
])
def test_success_band_follows_eq_4(target, band):
    assert rules.success_band(target) == pytest.approx(band)


def test_success_band_jumps_down_just_past_six_degrees():
    # Eq. 4's first case adds 0.3 deg up to |target| = 6; beyond it the band is |target| / 7.
    assert rules.success_band(6.0) > rules.success_band(6.01)


@pytest.mark.parametrize("target", [0.0, 6.0, -21.0, 40.0])
def test_zone_includes_its_edges_and_nothing_beyond(target):
    band = rules.success_band(target)
    assert rules.in_zone(band, target) and rules.in_zone(-band, target)
    assert not rules.in_zone(band + 1e-6, target) and not rules.in_zone(-band - 1e-6, target)


def test_step_reward_halves_the_penalty_inside_the_zone():
    assert rules.step_reward(10.0, 0.0) == pytest.approx(-0.1)
    assert rules.step_reward(-2.0, 40.0) == pytest.approx(-0.01)  # inside the 3 deg band: eta = 2
    assert rules.step_reward(-4.0, 40.0) == pytest.approx(-0.04)  # outside: eta = 1


def test_hold_counter_needs_120_consecutive_steps():
    hold = 0
    for _ in range(119):
        hold = rules.next_hold(hold, 0.1, 0.0)
    assert not rules.succeeded(hold)
    assert rules.next_hold(hold, 5.0, 0.0) == 0  # leaving the zone starts the count again
    hold = rules.next_hold(hold, 0.1, 0.0)
    assert hold == 120 and rules.succeeded(hold)
    assert rules.reward(0.1, 0.0, hold, held=True, step=500, worst_error=3.0) == rules.SUCCESS_REWARD
    assert rules.terminated(hold, held=True)


def test_episode_is_cut_at_4000_steps():
    assert not rules.truncated(3999) and rules.truncated(4000)


def test_drop_terminates():
    assert rules.terminated(0, held=False)
    assert not rules.terminated(0, held=True)


@given(step=st.integers(1, 4000), errors=st.lists(st.floats(-180, 180), min_size=1, max_size=50))
def test_dropping_never_pays_better_than_holding_on(step, errors):
    """A drop at ``step`` returns less than holding still, until the time limit, at any error the episode had."""
    worst = max(abs(e) for e in errors)
    dropped = rules.reward(errors[-1], 40.0, 0, held=False, step=step, worst_error=worst)
    for error in errors:
        held_still = rules.step_reward(error, 40.0) * (4000 - step + 1)  # this step and every one after it
        assert dropped < held_still


def test_a_drop_costs_the_same_wherever_the_part_was_as_it_fell():
    fell_near_target = rules.reward(0.5, 10.0, 0, held=False, step=3, worst_error=12.0)
    fell_far = rules.reward(-11.0, 10.0, 0, held=False, step=3, worst_error=12.0)
    assert fell_near_target == fell_far == pytest.approx(-(3998 * 12.0) / 100 - 10)


def test_angle_error_wraps_to_half_a_turn():
    assert rules.angle_error(170.0, -170.0) == pytest.approx(-20.0)
    assert rules.angle_error(10.0, 25.0) == pytest.approx(-15.0)


def _state(**changes) -> State:
    values = dict(time=0.0, arm_angle=-12.0, arm_velocity=30.0, finger_opening=0.004, part_angle=5.0,
                  part_velocity=-40.0, held=True)
    return State(**(values | changes))


def test_paper_observation_is_eq_2():
    obs = rules.observation(_state(), target=20.0, mode="paper")
    assert obs.shape == (5,)
    fields = rules.observation_fields(obs)
    assert fields["error"] == pytest.approx(-15.0, rel=1e-6)
    assert fields["finger_opening"] == pytest.approx(0.004, rel=1e-6)
    assert fields["arm_velocity"] == pytest.approx(30.0, rel=1e-6)
    assert fields["part_velocity"] == pytest.approx(-40.0, rel=1e-6)
    assert fields["dropped"] == 0.0 and "arm_angle" not in fields


def test_full_observation_adds_arm_angle_target_and_fine_error_and_flags_a_drop():
    obs = rules.observation(_state(held=False), target=20.0, mode="full")
    assert obs.shape == (rules.observation_size("full"),)
    fields = rules.observation_fields(obs)
    assert fields["arm_angle"] == pytest.approx(-12.0, rel=1e-6)
    assert fields["target"] == pytest.approx(20.0, rel=1e-6)
    assert fields["dropped"] == 1.0
    assert obs[7] == -1.0  # the fine copy of the -15 deg error, clipped at the zone's scale
    assert rules.observation(_state(part_angle=21.5), target=20.0)[7] == pytest.approx(0.5)
    assert all(math.isfinite(v) and abs(v) < 5 for v in obs)


def test_the_command_observation_is_the_part_observation_and_the_action_last_sent():
    state = State(time=0.0, arm_angle=12.0, arm_velocity=3.0, finger_opening=0.1, part_angle=-4.0, part_velocity=-2.0,
                  held=True)
    part = load_scene().part("2")
    command = rules.observation(state, 20.0, "command", part, command=(0.25, -0.5))
    assert np.array_equal(command[:12], rules.observation(state, 20.0, "part", part))
    assert command[12:].tolist() == [0.25, -0.5] and len(command) == rules.observation_size("command")
    assert [e["name"] for e in rules.observation_layout("command")][-2:] == ["arm_command", "grip_command"]
    with pytest.raises(ValueError, match="action last sent"):
        rules.observation(state, 20.0, "command", part)


def test_the_integral_observation_is_the_command_observation_and_the_error_integral_per_22_5_deg_s():
    state = State(time=0.0, arm_angle=12.0, arm_velocity=3.0, finger_opening=0.1, part_angle=-4.0, part_velocity=-2.0,
                  held=True)
    part = load_scene().part("1")
    obs = rules.observation(state, 20.0, "integral", part, command=(0.25, -0.5), error_integral=-4.5)
    assert np.array_equal(obs[:14], rules.observation(state, 20.0, "command", part, command=(0.25, -0.5)))
    assert obs[14] == pytest.approx(-0.2) and len(obs) == rules.observation_size("integral")
    layout = rules.observation_layout("integral")
    assert layout[-1]["name"] == "error_integral" and layout[-1]["scale"] == pytest.approx(1 / 22.5)
    with pytest.raises(ValueError, match="error integral"):
        rules.observation(state, 20.0, "integral", part, command=(0.25, -0.5))


def test_the_error_integral_sums_error_times_step_and_does_not_wind_up_past_its_bound():
    assert rules.integrate_error(1.0, -20.0, 0.01) == pytest.approx(0.8)
    wound = 0.0
    for _ in range(100_000):
        wound = rules.integrate_error(wound, 40.0, 0.01)
    assert wound == rules.INTEGRAL_BOUND  # held at the bound that the observation can show
    assert rules.integrate_error(wound, -40.0, 0.01) == pytest.approx(rules.INTEGRAL_BOUND - 0.4)  # and unwinds at once
