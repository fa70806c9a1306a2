"""What only a simulation adds: the latency, the noise, the cell drawn per episode and the time limit, each one
piece, drawn from the env's generator in one fixed order; the mock robot delays and perturbs alike."""

import numpy as np
import pytest
from gymnasium.utils import seeding

from pivotctl import rules
from pivotctl.backends.base import State
from pivotctl.env import PivotEnv
from pivotctl.interface import SCALE_ANGLE
from pivotctl.randomization import draw
from pivotctl.robots.cell import CellJoints
from pivotctl.robots.limits import cell_limits
from pivotctl.robots.mock import MockDriver, held_plant
from pivotctl.robots.sensor import MockPartSensor
from pivotctl.scene import load_scene, scene_from_dict
from pivotctl.wrappers import ActionLatency, CellRandomization, DelayLine, ObservationNoise, SimEffects, TimeLimit

NOMINAL = load_scene()
RANDOMIZED = scene_from_dict({"randomize": {"part_mass": [0.8, 1.2], "sliding": [0.9, 1.1], "latency_max": 2,
                                            "observation_noise": 0.3}})
STATE = State(time=0.0, arm_angle=3.0, arm_velocity=1.0, finger_opening=0.002, part_angle=-2.0, part_velocity=4.0,
              held=True)


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_a_delay_line_gives_back_each_value_delay_pushes_later_and_its_fill_until_then(delay):
    line = DelayLine(delay, "held")
    out = [line.push(i) for i in range(6)]
    assert out == ["held"] * delay + list(range(6 - delay)) and line.delay == delay
    with pytest.raises(ValueError, match=">= 0"):
        DelayLine(-1, 0)


def test_the_nominal_cell_has_only_the_time_limit_and_a_randomized_one_every_effect_of_its_ranges():
    assert SimEffects.for_scene(NOMINAL, "1", randomize=True) == SimEffects(TimeLimit(NOMINAL.task.max_steps))
    assert SimEffects.for_scene(RANDOMIZED, "1", randomize=False) == SimEffects(TimeLimit(RANDOMIZED.task.max_steps))
    effects = SimEffects.for_scene(RANDOMIZED, "2", randomize=True)
    assert effects.cells == CellRandomization(RANDOMIZED, "2")
    assert effects.latency == ActionLatency(2) and effects.noise == ObservationNoise(0.3)
    quiet = scene_from_dict({"randomize": {"latency_max": 1}})
    assert SimEffects.for_scene(quiet, "1", randomize=True).noise is None  # no noise drawn where there is none


def test_the_time_limit_truncates_an_episode_that_has_not_ended_at_its_last_step():
    limit = TimeLimit(5)
    assert [limit.truncated(step, False) for step in (4, 5, 6)] == [False, True, True]
    assert not limit.truncated(5, terminated=True)
    env = PivotEnv(scene_from_dict({"task": {"max_steps": 5, "hold_steps": 2}}), target_range=(30.0, 30.0))
    env.reset(seed=0)
    flags = [env.step(np.array([0.0, 1.0], dtype=np.float32))[2:4] for _ in range(5)]
    assert flags == [(False, False)] * 4 + [(False, True)]


def test_observation_noise_moves_the_observed_arm_and_part_angles_only():
    noisy = ObservationNoise(0.5).perturb(STATE, np.random.default_rng(1))
    arm, part = np.random.default_rng(1).normal(0.0, 0.5, size=2)
    assert (noisy.arm_angle, noisy.part_angle) == (STATE.arm_angle + arm, STATE.part_angle + part)
    assert (noisy.arm_velocity, noisy.part_velocity, noisy.finger_opening, noisy.held) == (1.0, 4.0, 0.002, True)


def test_a_randomized_reset_draws_target_start_cell_latency_then_noise_from_the_env_generator_in_that_order():
    """The order seeded training depends on: the same seed gives the same episode."""
    env = PivotEnv(RANDOMIZED, randomize=True)
    for seed in range(4):
        obs, info = env.reset(seed=seed)
        rng = seeding.np_random(seed)[0]
        target = rng.uniform(*env.target_range)
        rng.uniform(-env.init_noise, env.init_noise, size=2)
        cell = draw(RANDOMIZED, "1", rng)
        latency = int(rng.integers(0, 3))
        _, part_noise = rng.normal(0.0, 0.3, size=2)
        assert env.target == target and env.part == cell.part("1") and env.latency == latency
        observed = rules.angle_error(env.state.part_angle + part_noise, target)
        assert obs[0] == np.float32(observed * SCALE_ANGLE) and info["error"] == rules.angle_error(env.state.part_angle,
                                                                                                  target)


@pytest.mark.parametrize("latency", [0, 2])
def test_the_mock_robot_delays_its_setpoints_as_the_env_s_delay_line_delays_commands(latency):
    scene, limits, joints = NOMINAL, cell_limits(NOMINAL), CellJoints(NOMINAL, "1")
    robot = MockDriver(held_plant("mujoco", scene, "1", seed=0), limits, joints, latency=latency)
    held = robot.connect().commanded
    line = DelayLine(latency, held)
    for i in range(1, 6):
        setpoint = held + np.array([1e-4 * i, 0.0])
        robot.write(setpoint)
        robot.wait()
        assert robot.plant.commanded == pytest.approx(joints.to_command(line.push(setpoint)), abs=1e-12)


def test_the_mock_part_sensor_perturbs_the_part_angle_as_the_env_s_observation_noise_does():
    """Same spread, no bias, and only the angle: what training with noise prepared a policy for."""
    scene, limits = NOMINAL, cell_limits(NOMINAL)
    robot = MockDriver(held_plant("mujoco", scene, "1", seed=0), limits, CellJoints(scene, "1"))
    sensor = MockPartSensor(robot, noise=0.3, seed=5)
    true = robot.plant_state()
    read = np.array([sensor.read().angle for _ in range(4000)]) - true.part_angle
    noise, rng = ObservationNoise(0.3), np.random.default_rng(5)
    observed = np.array([noise.perturb(true, rng).part_angle for _ in range(4000)]) - true.part_angle
    assert abs(read.mean()) < 0.03 and abs(observed.mean()) < 0.03
    assert read.std() == pytest.approx(observed.std(), rel=0.08) == pytest.approx(0.3, rel=0.08)
    assert sensor.read().velocity == true.part_velocity and sensor.read().held == true.held
