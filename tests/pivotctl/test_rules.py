"""The task rules against the paper's equations (3) and (4) and the text of section 3."""


import pytest
from hypothesis import given
from hypothesis import strategies as st

from pivotctl import rules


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


def test_the_error_integral_sums_error_times_step_and_does_not_wind_up_past_its_bound():
    assert rules.integrate_error(1.0, -20.0, 0.01, 225.0) == pytest.approx(0.8)
    wound = 0.0
    for _ in range(100_000):
        wound = rules.integrate_error(wound, 40.0, 0.01, 225.0)
    assert wound == 225.0  # held at its bound
    assert rules.integrate_error(wound, -40.0, 0.01, 225.0) == pytest.approx(225.0 - 0.4)  # and unwinds at once
