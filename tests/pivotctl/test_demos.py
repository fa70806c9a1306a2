"""Scripted demonstrations and behaviour cloning: the warm start of training with smoothed setpoints."""

import dataclasses
import json

import numpy as np
import torch

from pivotctl import runs
from pivotctl.demos import Imitation, collect
from pivotctl.presets import PRESETS, preset
from pivotctl.robots.limits import cell_limits
from pivotctl.scene import load_scene, scene_to_dict
from pivotctl.scripted import TILTED, TUNINGS
from pivotctl.train import _new_model, _vec_env, resume_settings, train

SCENE = load_scene()
SMOOTHED = runs.EnvSpec(scene=scene_to_dict(SCENE), smoothing=cell_limits(SCENE).to_dict())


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
    short = dataclasses.replace(SMOOTHED, scene=scene_to_dict(scene))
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


def test_a_run_with_demonstrations_is_evaluated_before_its_first_step(tmp_path):
    config = dataclasses.replace(preset("smoke"), demos=2, eval_runs=1)
    spec = runs.EnvSpec(scene=scene_to_dict(SCENE))
    train(spec, "smoke", config, seed=0, run_dir=tmp_path / "run")
    steps = [row.split(",")[0] for row in (tmp_path / "run" / runs.EVALUATIONS).read_text().splitlines()[1:]]
    assert steps[0] == "0" and len(steps) >= 2
    assert json.loads((tmp_path / "run" / runs.RUN_FILE).read_text())["config"]["demos"] == 2


def test_a_run_records_its_teacher_and_resumes_with_it(tmp_path):
    smoothing = cell_limits(SCENE).to_dict()
    config = dataclasses.replace(preset("smoke"), demos=2, eval_runs=1, demo_tuning="tilted", demo_successes_only=True)
    spec = runs.EnvSpec(scene=scene_to_dict(SCENE), smoothing=smoothing)
    train(spec, "smoke", config, seed=0, run_dir=tmp_path / "run")
    saved = json.loads((tmp_path / "run" / runs.RUN_FILE).read_text())["config"]
    assert saved["demo_tuning"] == "tilted" and saved["demo_successes_only"] is True
    assert resume_settings(tmp_path / "run")[2] == config


def test_every_preset_names_a_teacher_tuning_that_exists():
    assert {p.demo_tuning for p in PRESETS.values()} <= {None, *TUNINGS}
    tilted = dataclasses.replace(PRESETS["deploy"], demo_tuning="tilted", demo_successes_only=True, demos=4000,
                                 demo_epochs=200)
    assert PRESETS["deploy-tilted"] == tilted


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


def test_a_run_with_an_imitation_anchor_resumes(tmp_path):
    config = dataclasses.replace(preset("smoke"), demos=2, demo_anchor=2, eval_runs=1)
    spec = runs.EnvSpec(scene=scene_to_dict(SCENE))
    first = train(spec, "smoke", config, seed=0, run_dir=tmp_path / "run")
    longer = dataclasses.replace(config, total_steps=config.total_steps + 1024)
    resumed = train(spec, "smoke", longer, seed=0, run_dir=tmp_path / "run", resume=True)
    assert first.status == resumed.status == "finished" and resumed.steps_done > first.steps_done
