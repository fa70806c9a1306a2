"""Domain randomization: each training episode draws its cell within the scene's ranges; evaluation sees the nominal cell."""

import numpy as np
import pytest

from pivotctl import interface, rules
from pivotctl.env import PivotEnv
from pivotctl.randomization import draw
from pivotctl.scene import load_scene, scene_from_dict

NOMINAL = load_scene()
RANGES = {"part_mass": [0.5, 1.5], "part_length": [0.6, 1.0], "sliding": [0.8, 1.2], "gripper_kp": [0.9, 1.1]}


def test_a_drawn_cell_lies_within_the_ranges_and_follows_the_seed():
    scene = scene_from_dict({"randomize": RANGES})
    drawn = [draw(scene, "1", np.random.default_rng(seed)) for seed in range(20)]
    masses = [d.part("1").mass / NOMINAL.part("1").mass for d in drawn]
    assert 0.5 <= min(masses) < max(masses) <= 1.5
    assert all(0.8 <= d.contact.sliding / NOMINAL.contact.sliding <= 1.2 for d in drawn)
    assert all(d.part("2") == NOMINAL.part("2") and d.arm == NOMINAL.arm for d in drawn)
    assert draw(scene, "1", np.random.default_rng(3)) == draw(scene, "1", np.random.default_rng(3))


def test_without_ranges_nothing_changes():
    assert not NOMINAL.randomize.active
    assert draw(NOMINAL, "1", np.random.default_rng(0)) == NOMINAL


def test_training_envs_hold_a_new_part_each_episode_and_evaluation_envs_the_nominal_one():
    scene = scene_from_dict({"randomize": RANGES})
    training, evaluation = PivotEnv(scene, randomize=True), PivotEnv(scene)
    masses = set()
    for seed in range(5):
        training.reset(seed=seed)
        evaluation.reset(seed=seed)
        masses.add(training.part.mass)
        assert evaluation.part == NOMINAL.part("1")
    assert len(masses) == 5


def test_latency_delays_actions_by_whole_control_steps():
    env = PivotEnv(scene_from_dict({"randomize": {"latency_max": 2}}), randomize=True)
    latencies = set()
    for seed in range(12):
        env.reset(seed=seed)
        latencies.add(env.latency)
        commands = []
        for _ in range(4):
            env.step(np.array([0.5, 1.0], dtype=np.float32))
            commands.append(env.sim.commanded[0])
        held = [c for c in commands if c != pytest.approx(20.0)]
        assert len(held) == env.latency
    assert latencies == {0, 1, 2}


def test_observation_noise_perturbs_what_the_policy_sees_not_the_cell():
    env = PivotEnv(scene_from_dict({"randomize": {"observation_noise": 1.0}}), randomize=True)
    obs, info = env.reset(seed=0, options={"target": 10.0})
    assert interface.observation_fields(obs)["error"] != pytest.approx(info["error"], abs=1e-3)
    assert info["error"] == pytest.approx(env.state.part_angle - 10.0)


def test_the_part_observation_tells_the_policy_what_it_holds():
    env = PivotEnv(NOMINAL, part="3", observation="part")
    obs, _ = env.reset(seed=0)
    part = NOMINAL.part("3")
    assert obs.shape == (12,) == env.observation_space.shape
    assert obs[8:11] == pytest.approx([part.mass, part.length / 0.2, part.width / 0.2])
    error = interface.observation_fields(obs)["error"]
    assert obs[11] == pytest.approx(max(-3.0, min(3.0, error / rules.success_band(env.target))))
