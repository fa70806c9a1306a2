"""The gymnasium environment: API conformance, reproducibility, configuration."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import pivotctl
from pivotctl import interface
from pivotctl.env import PivotEnv, TargetError
from pivotctl.scene import scene_from_dict

RANDOMIZED = scene_from_dict({"randomize": {"part_mass": [0.5, 1.5], "latency_max": 2, "observation_noise": 0.2}})


@pytest.mark.parametrize("kwargs", [{}, {"actuator": "torque"}, {"observation": "paper", "part": "3"},
                                    {"observation": "part", "scene": RANDOMIZED, "randomize": True},
                                    {"observation": "command", "scene": RANDOMIZED, "randomize": True},
                                    {"observation": "integral", "scene": RANDOMIZED, "randomize": True}])
def test_gymnasium_check_env_passes(kwargs):
    gym_check_env(PivotEnv(**kwargs), skip_render_check=True)


def test_stable_baselines3_check_env_passes():
    sb3_check_env(PivotEnv(), warn=True)


@pytest.mark.parametrize("env_id", [pivotctl.ENV_ID, "pivotctl.env:" + pivotctl.ENV_ID])
def test_registered_id_makes_the_env_with_keyword_arguments(env_id):
    env = gym.make(env_id, part="2", observation="paper")
    assert env.unwrapped.sim.part_name == "2"
    assert env.observation_space.shape == (5,)


def _trajectory(env, seed, steps=60):
    obs, info = env.reset(seed=seed)
    out = [obs]
    rng = np.random.default_rng(0)
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(-1, 1, size=2).astype(np.float32))
        out.append(obs)
    return info["target"], np.array(out)


def test_reset_with_a_seed_is_reproducible():
    target_a, a = _trajectory(PivotEnv(), seed=7)
    target_b, b = _trajectory(PivotEnv(), seed=7)
    target_c, _ = _trajectory(PivotEnv(), seed=8)
    assert target_a == target_b and np.array_equal(a, b)
    assert target_c != target_a


def test_observations_do_not_share_memory():
    env = PivotEnv()
    first, _ = env.reset(seed=0)
    second, *_ = env.step(np.zeros(2, dtype=np.float32))
    assert not np.shares_memory(first, second)


def test_targets_are_drawn_from_the_configured_range():
    env = PivotEnv(target_range=(-10.0, 5.0))
    targets = [env.reset(seed=s)[1]["target"] for s in range(30)]
    assert min(targets) >= -10.0 and max(targets) <= 5.0 and max(targets) - min(targets) > 5.0
    assert env.reset(options={"target": -7.5})[1]["target"] == -7.5
    with pytest.raises(TargetError, match="outside the target range"):
        env.reset(options={"target": 20.0})
    with pytest.raises(TargetError):
        PivotEnv(target_range=(-50.0, 0.0))


def test_holding_still_runs_to_the_4000_step_limit_and_beats_dropping():
    env = PivotEnv()
    env.reset(seed=0, options={"target": 40.0})
    hold = np.array([0.0, 1.0], dtype=np.float32)  # arm at 0, grip closed: the part stays 40 deg off
    total, steps, terminated, truncated = 0.0, 0, False, False
    while not (terminated or truncated):
        _, reward, terminated, truncated, info = env.step(hold)
        total, steps = total + reward, steps + 1
    assert steps == 4000 and truncated and not terminated and not info["dropped"]

    obs, _ = env.reset(seed=0, options={"target": 40.0})
    drop_return, terminated = 0.0, False
    while not terminated:
        obs, reward, terminated, truncated, info = env.step(np.array([0.0, -1.0], dtype=np.float32))
        drop_return += reward
    assert info["dropped"] and obs[4] == 1.0
    assert drop_return < total


def test_actions_are_clipped_and_non_finite_actions_refused():
    env = PivotEnv()
    env.reset(seed=0)
    for _ in range(200):
        _, _, _, _, info = env.step(np.array([5.0, 5.0], dtype=np.float32))
    assert info["arm_angle"] <= env.scene.arm.joint_limit_deg
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0], dtype=np.float32))


def test_paper_observation_mode_is_eq_2():
    env = PivotEnv(observation="paper")
    obs, info = env.reset(seed=3)
    assert obs.shape == (5,)
    assert interface.observation_fields(obs)["error"] == pytest.approx(info["error"], abs=1e-4)


def test_the_part_observation_describes_the_declared_part_where_it_differs_from_the_one_held():
    scene = scene_from_dict({})
    declared = scene.part("2")
    told = PivotEnv(observation="part", declared_part=declared)
    honest = PivotEnv(observation="part")
    obs_told, _ = told.reset(seed=3, options={"target": 10.0})
    obs_honest, _ = honest.reset(seed=3, options={"target": 10.0})
    assert obs_told[8] == pytest.approx(declared.mass) and obs_honest[8] == pytest.approx(scene.part("1").mass)
    assert np.array_equal(obs_told[:8], obs_honest[:8])  # the same cell, the same part held


def test_the_command_observation_ends_with_the_action_last_sent():
    env = PivotEnv(observation="command")
    obs, _ = env.reset(seed=1, options={"target": 10.0})
    assert obs[-1] == 1.0 and obs[-2] == pytest.approx(obs[5] * 45 / 40, abs=1e-6)  # the hold: arm where it is, closed
    obs, *_ = env.step(np.array([0.3, 2.0]))
    assert obs[-2:].tolist() == pytest.approx([0.3, 1.0])  # as sent, clipped as the env clips it


def test_the_integral_observation_sums_the_observed_error_from_the_reset_on():
    env = PivotEnv(observation="integral")
    dt = env.scene.sim.control_dt
    obs, _ = env.reset(seed=1, options={"target": 10.0})
    total = obs[0] * 45 * dt
    assert obs[-1] * 22.5 == pytest.approx(total, rel=1e-5)
    for _ in range(5):
        obs, *_ = env.step(np.array([0.0, 1.0]))
        total += obs[0] * 45 * dt
    assert obs[-1] * 22.5 == pytest.approx(total, rel=1e-4) and total < -0.5  # the part short of +10 deg all along
    obs, _ = env.reset(seed=2, options={"target": -10.0})
    assert obs[-1] * 22.5 == pytest.approx(obs[0] * 45 * dt, rel=1e-5)  # a new episode starts a new sum
