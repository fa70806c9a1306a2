"""Scripted demonstrations and behaviour cloning: the warm start of training with smoothed setpoints."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pivotctl import runs
from pivotctl.demos import Imitation, collect, command_noise
from pivotctl.interface import observation_layout
from pivotctl.presets import PRESETS, preset
from pivotctl.robots.limits import cell_limits
from pivotctl.scene import load_scene
from pivotctl.train import _new_model, _vec_env, resume_settings, train
from pivotctl.tunings import TILTED, TUNINGS

SCENE = load_scene()
SHORT_EPISODES = load_scene(Path(__file__).parents[1] / "short_episodes.toml")
"""The cell with episodes of 6 s: a short training run's evaluations end sooner."""
SMOOTHED = runs.EnvSpec(scene=SCENE, smoothing=cell_limits(SCENE).to_dict())


def test_demonstrations_pair_each_observation_with_the_scripted_action():
    observations, actions = collect(SMOOTHED, 2, seed=0)
    assert observations.shape == (len(actions), 8) and actions.shape == (len(actions), 2)
    assert np.abs(actions).max() <= 1.0 and len(actions) > 100


def test_noisy_demonstrations_visit_other_states_but_record_clean_actions():
    clean, _ = collect(SMOOTHED, 1, seed=0)
    noisy, actions = collect(SMOOTHED, 1, seed=0, noise=(0.1, 0.03))
    assert not np.allclose(clean[5:20], noisy[5:20])
    assert np.abs(actions).max() <= 1.0


def test_demonstrations_take_the_backends_in_turn_as_the_training_envs_do():
    turns, _ = collect(SMOOTHED, 2, seed=4, backends=("mujoco", "pybullet"))
    mujoco, _ = collect(SMOOTHED, 1, seed=4)
    pybullet, _ = collect(dataclasses.replace(SMOOTHED, backend="pybullet"), 1, seed=5)  # episode 1 has seed 4 + 1
    assert np.array_equal(turns, np.concatenate([mujoco, pybullet]))
    assert not np.array_equal(mujoco[:len(pybullet)], pybullet[:len(mujoco)])  # the simulators differ


def test_the_teacher_tuning_is_the_one_asked_for():
    _, smoothed = collect(SMOOTHED, 1, seed=2)
    _, tilted = collect(SMOOTHED, 1, seed=2, tuning=TILTED)
    assert not np.array_equal(smoothed[:20], tilted[:20])


def test_demonstrations_can_leave_out_the_episodes_the_teacher_fails():
    """In 130 control steps no pivot also holds the zone for its 120: every episode times out."""
    scene = dataclasses.replace(SCENE, task=dataclasses.replace(SCENE.task, max_steps=130))
    short = dataclasses.replace(SMOOTHED, scene=scene)
    _, every = collect(short, 2, seed=0)
    _, successes = collect(short, 2, seed=0, successes_only=True)
    assert len(every) == 260 and len(successes) == 0
    _, kept = collect(SMOOTHED, 2, seed=0, successes_only=True)
    assert len(kept) == len(collect(SMOOTHED, 2, seed=0)[1])  # the nominal teacher succeeds in both


def test_cloning_fits_the_policy_mean_to_the_demonstrations(tmp_path):
    torch.manual_seed(0)
    observations, actions = collect(SMOOTHED, 3, seed=1)
    config = preset("smoke")
    model = _new_model(_vec_env(SMOOTHED, config, 0), config, 0, tmp_path)

    def error() -> float:
        predicted, _ = model.predict(observations, deterministic=True)
        return float(np.mean((predicted - actions) ** 2))

    before = error()
    Imitation(model, observations, actions, learning_rate=3e-3).fit(epochs=30, batch_size=64)
    assert error() < before / 10


@pytest.mark.slow
def test_a_run_with_demonstrations_is_evaluated_before_its_first_step(tmp_path):
    config = dataclasses.replace(preset("smoke"), demos=2, eval_runs=1)
    spec = runs.EnvSpec(scene=SHORT_EPISODES)
    train(spec, "smoke", config, seed=0, run_dir=tmp_path / "run")
    steps = [row.split(",")[0] for row in (tmp_path / "run" / runs.EVALUATIONS).read_text().splitlines()[1:]]
    assert steps[0] == "0" and len(steps) >= 2
    assert json.loads((tmp_path / "run" / runs.RUN_FILE).read_text())["config"]["demos"] == 2


@pytest.mark.slow
def test_a_run_records_its_teacher_and_resumes_with_it(tmp_path):
    smoothing = cell_limits(SHORT_EPISODES).to_dict()
    config = dataclasses.replace(preset("smoke"), demos=2, eval_runs=1, demo_tuning="tilted", demo_successes_only=True)
    spec = runs.EnvSpec(scene=SHORT_EPISODES, smoothing=smoothing)
    train(spec, "smoke", config, seed=0, run_dir=tmp_path / "run")
    saved = json.loads((tmp_path / "run" / runs.RUN_FILE).read_text())["config"]
    assert saved["demo_tuning"] == "tilted" and saved["demo_successes_only"] is True
    assert resume_settings(tmp_path / "run")[2] == config


def test_every_preset_names_a_teacher_tuning_that_exists():
    assert {p.demo_tuning for p in PRESETS.values()} <= {None, *TUNINGS}
    assert PRESETS["deploy"].demo_tuning == "tilted" and PRESETS["deploy"].demo_successes_only


def _imitation(tmp_path, grip_expectile: float = 0.5, observations=None, actions=None, noise=None) -> Imitation:
    config = preset("smoke")
    model = _new_model(_vec_env(SMOOTHED, config, 0), config, 0, tmp_path)
    if observations is None:
        observations, actions = np.zeros((1, 8)), np.zeros((1, 2))
    return Imitation(model, observations, actions, seed=0, grip_expectile=grip_expectile, observation_noise=noise)


def test_the_grip_expectile_makes_a_looser_grip_cost_more_than_an_equally_tighter_one(tmp_path):
    imitation = _imitation(tmp_path, grip_expectile=0.9)
    wanted = torch.tensor([[0.0, 0.5]])
    looser, tighter = imitation.loss(torch.tensor([[0.0, 0.4]]), wanted), imitation.loss(torch.tensor([[0.0, 0.6]]), wanted)
    assert float(looser / tighter) == pytest.approx(9.0)
    arm_low, arm_high = imitation.loss(torch.tensor([[-0.1, 0.5]]), wanted), imitation.loss(torch.tensor([[0.1, 0.5]]), wanted)
    assert float(arm_low) == pytest.approx(float(arm_high))  # the arm's error stays symmetric


def test_at_an_expectile_of_one_half_the_loss_is_the_mean_squared_error(tmp_path):
    imitation = _imitation(tmp_path)
    predicted, wanted = torch.tensor([[0.2, -0.3], [0.5, 0.9]]), torch.tensor([[0.1, 0.4], [-0.2, 1.0]])
    assert float(imitation.loss(predicted, wanted)) == pytest.approx(float(torch.nn.functional.mse_loss(predicted, wanted)))


@pytest.mark.parametrize("expectile", [0.0, 1.0, -0.2])
def test_an_expectile_outside_the_open_unit_interval_is_refused(tmp_path, expectile):
    with pytest.raises(ValueError, match="strictly between 0 and 1"):
        _imitation(tmp_path, grip_expectile=expectile)


def test_a_clone_fitted_with_a_high_grip_expectile_grips_tighter_than_the_teacher_where_it_misses(tmp_path):
    observations, actions = collect(SMOOTHED, 2, seed=1)

    def grip_bias(expectile: float) -> float:
        torch.manual_seed(0)
        imitation = _imitation(tmp_path, expectile, observations, actions)
        imitation.fit(epochs=30, batch_size=64)
        predicted, _ = imitation.policy.predict(observations, deterministic=True)
        return float(np.mean(predicted[:, 1] - actions[:, 1]))

    assert grip_bias(0.9) > grip_bias(0.5) + 0.05


def test_imitation_steps_between_updates_pull_the_policy_back_to_the_demonstrations(tmp_path):
    observations, actions = collect(SMOOTHED, 2, seed=3)
    config = preset("smoke")
    model = _new_model(_vec_env(SMOOTHED, config, 0), config, 0, tmp_path)
    imitation = Imitation(model, observations, actions, seed=0)
    imitation.fit(epochs=20, batch_size=64)
    with torch.no_grad():  # a PPO update that moved the policy away
        for parameter in model.policy.action_net.parameters():
            parameter.add_(0.2)
    drifted = float(np.mean((model.predict(observations, deterministic=True)[0] - actions) ** 2))
    imitation.steps(50, batch_size=64)
    assert float(np.mean((model.predict(observations, deterministic=True)[0] - actions) ** 2)) < drifted / 2


@pytest.mark.slow
def test_a_run_with_an_imitation_anchor_resumes(tmp_path):
    config = dataclasses.replace(preset("smoke"), demos=2, demo_anchor=2, eval_runs=1)
    spec = runs.EnvSpec(scene=SHORT_EPISODES)
    first = train(spec, "smoke", config, seed=0, run_dir=tmp_path / "run")
    longer = dataclasses.replace(config, total_steps=config.total_steps + 1024)
    resumed = train(spec, "smoke", longer, seed=0, run_dir=tmp_path / "run", resume=True)
    assert first.status == resumed.status == "finished" and resumed.steps_done > first.steps_done


def test_command_noise_falls_on_the_action_last_sent_and_nowhere_else():
    names = [field["name"] for field in observation_layout("integral")]
    noise = command_noise("integral", (0.05, 0.2))
    assert noise[names.index("arm_command")] == pytest.approx(0.05)
    assert noise[names.index("grip_command")] == pytest.approx(0.2)
    assert np.count_nonzero(noise) == 2
    assert command_noise("full", (0.05, 0.2)) is None  # no such input
    assert command_noise("integral", (0.0, 0.0)) is None


def test_noise_on_an_input_that_copies_the_label_teaches_the_clone_not_to_copy_it(tmp_path):
    rng = np.random.default_rng(0)
    observations = rng.uniform(-1.0, 1.0, (4000, 8)).astype(np.float32)
    observations[:, 7] = observations[:, 0]  # a last-sent action that equals the next one, as a held grip does
    actions = np.stack([np.zeros(4000), 0.8 * observations[:, 0]], axis=1).astype(np.float32)

    def gain(noise: np.ndarray | None) -> float:
        torch.manual_seed(0)
        imitation = _imitation(tmp_path, 0.5, observations, actions, noise)
        imitation.fit(epochs=20, batch_size=256)
        policy, probe = imitation.policy, torch.zeros((1, 8), requires_grad=True)
        latent = policy.mlp_extractor.forward_actor(policy.extract_features(probe, policy.pi_features_extractor))
        grip = policy.action_net(latent)
        return float(torch.autograd.grad(grip[0, 1], probe)[0][0, 7])

    noise = np.zeros(8, dtype=np.float32)
    noise[7] = 0.3
    assert abs(gain(noise)) < abs(gain(None)) / 3
