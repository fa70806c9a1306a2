"""The policy interface: each observation mode's layout and scales, the one decoding of actions, the hold, and a
new observation mode that needs nothing but its definition and its registration to run in the env and on a robot."""

import json
import math
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from pivotctl import interface
from pivotctl.backends.base import State
from pivotctl.deploy import DeployLoop, MockSetup, mock_robot
from pivotctl.env import PivotEnv
from pivotctl.interface import SCALE_ANGLE, Actions, Mode, PolicyInterface, Reading, Term
from pivotctl.robots.limits import cell_limits
from pivotctl.robots.smoother import Smoother
from pivotctl.scene import load_scene, scene_from_dict

SCENE = load_scene()
LIMITS = cell_limits(SCENE)
EXAMPLES = Path(__file__).parents[2] / "examples"


def _state(**changes) -> State:
    values = dict(time=0.0, arm_angle=-12.0, arm_velocity=30.0, finger_opening=0.004, part_angle=5.0,
                  part_velocity=-40.0, held=True)
    return State(**(values | changes))


def test_paper_observation_is_eq_2():
    obs = interface.observation(_state(), target=20.0, mode="paper")
    assert obs.shape == (5,)
    fields = interface.observation_fields(obs)
    assert fields["error"] == pytest.approx(-15.0, rel=1e-6)
    assert fields["finger_opening"] == pytest.approx(0.004, rel=1e-6)
    assert fields["arm_velocity"] == pytest.approx(30.0, rel=1e-6)
    assert fields["part_velocity"] == pytest.approx(-40.0, rel=1e-6)
    assert fields["dropped"] == 0.0 and "arm_angle" not in fields


def test_full_observation_adds_arm_angle_target_and_fine_error_and_flags_a_drop():
    obs = interface.observation(_state(held=False), target=20.0, mode="full")
    assert obs.shape == (interface.observation_size("full"),)
    fields = interface.observation_fields(obs)
    assert fields["arm_angle"] == pytest.approx(-12.0, rel=1e-6)
    assert fields["target"] == pytest.approx(20.0, rel=1e-6)
    assert fields["dropped"] == 1.0
    assert obs[7] == -1.0  # the fine copy of the -15 deg error, clipped at the zone's scale
    assert interface.observation(_state(part_angle=21.5), target=20.0)[7] == pytest.approx(0.5)
    assert all(math.isfinite(v) and abs(v) < 5 for v in obs)


def test_the_command_observation_is_the_part_observation_and_the_action_last_sent():
    state = State(time=0.0, arm_angle=12.0, arm_velocity=3.0, finger_opening=0.1, part_angle=-4.0, part_velocity=-2.0,
                  held=True)
    part = load_scene().part("2")
    command = interface.observation(state, 20.0, "command", part, command=(0.25, -0.5))
    assert np.array_equal(command[:12], interface.observation(state, 20.0, "part", part))
    assert command[12:].tolist() == [0.25, -0.5] and len(command) == interface.observation_size("command")
    assert [e["name"] for e in interface.observation_layout("command")][-2:] == ["arm_command", "grip_command"]
    with pytest.raises(ValueError, match="action last sent"):
        interface.observation(state, 20.0, "command", part)


def test_the_integral_observation_is_the_command_observation_and_the_error_integral_per_22_5_deg_s():
    state = State(time=0.0, arm_angle=12.0, arm_velocity=3.0, finger_opening=0.1, part_angle=-4.0, part_velocity=-2.0,
                  held=True)
    part = load_scene().part("1")
    obs = interface.observation(state, 20.0, "integral", part, command=(0.25, -0.5), error_integral=-4.5)
    assert np.array_equal(obs[:14], interface.observation(state, 20.0, "command", part, command=(0.25, -0.5)))
    assert obs[14] == pytest.approx(-0.2) and len(obs) == interface.observation_size("integral")
    layout = interface.observation_layout("integral")
    assert layout[-1]["name"] == "error_integral" and layout[-1]["scale"] == pytest.approx(1 / 22.5)
    with pytest.raises(ValueError, match="error integral"):
        interface.observation(state, 20.0, "integral", part, command=(0.25, -0.5))




def test_every_mode_is_registered_with_a_layout_as_long_as_its_observation():
    state = _state()
    for name, mode in interface.MODES.items():
        obs = interface.observation(state, 20.0, name, SCENE.part("1"), command=(0.0, 1.0), error_integral=0.0)
        assert obs.dtype == np.float32 and len(obs) == mode.size == len(interface.observation_layout(name))
    with pytest.raises(ValueError, match="unknown observation mode 'nope'"):
        interface.find_mode("nope")
    with pytest.raises(ValueError, match="already registered"):
        interface.register(interface.FULL)


@pytest.mark.parametrize("example", sorted(p.name for p in EXAMPLES.glob("policy-*")))
def test_the_committed_exports_describe_their_policy_as_the_interface_does(example):
    """An export's policy.json is written from the interface: the committed ones read as it writes them now."""
    record = json.loads((EXAMPLES / example / "export" / "policy.json").read_text())
    env = record["env"]
    scene = scene_from_dict(env["scene"])
    assert record["observation_layout"] == interface.observation_layout(env["observation"])
    assert record["action_layout"] == interface.action_layout(env["actuator"], scene.arm.joint_limit_deg)
    assert record["contract"] == interface.contract(env["observation"], env["actuator"], scene)


def test_an_action_commands_the_arm_over_its_joint_limit_and_the_grip_from_open_to_closed():
    policy = PolicyInterface("full", SCENE)
    limit = SCENE.arm.joint_limit_deg
    assert policy.decode(np.array([0.5, -1.0])) == (0.5 * limit, 0.0)
    assert policy.decode([3.0, 1.0]) == (limit, 1.0) and policy.command == (1.0, 1.0)  # clipped, and recorded as sent
    assert policy.actions.action(*policy.decode([-0.25, 0.5])) == pytest.approx((-0.25, 0.5))  # the inverse
    assert Actions.for_scene(SCENE, "torque").commands((0.5, 0.0)) == (0.5, 0.5)  # the motor command itself
    with pytest.raises(ValueError, match="finite"):
        policy.decode([math.nan, 0.0])


def test_the_hold_counts_consecutive_steps_in_the_zone_and_a_drop_resets_it():
    policy = PolicyInterface("full", scene_from_dict({"task": {"hold_steps": 3}}))
    policy.reset((0.0, 1.0))
    inside, outside = 0.1, 5.0
    assert [policy.count(_state(), e, 0.0) for e in (inside, inside, outside, inside)] == [1, 2, 0, 1]
    assert policy.count(_state(held=False), inside, 0.0) == 0
    for _ in range(3):
        policy.count(_state(), inside, 0.0)
    assert policy.succeeded


def test_the_integral_mode_sums_the_observed_error_from_each_reset():
    policy = PolicyInterface("integral", SCENE)
    for _ in range(2):
        policy.reset((0.0, 1.0))
        first = policy.observe(_state(part_angle=5.0), 10.0, SCENE.part("1"))
        second = policy.observe(_state(part_angle=5.0), 10.0, SCENE.part("1"))
        dt = SCENE.sim.control_dt
        assert first[-1] == pytest.approx(-5.0 * dt / 22.5) and second[-1] == pytest.approx(-10.0 * dt / 22.5)


class LastTwoPartAngles:
    """The part's angle at this control step and at the one before (at the first step, twice the first)."""

    def __init__(self) -> None:
        self.angles: deque[float] = deque(maxlen=2)

    def observe(self, reading: Reading) -> None:
        if not self.angles:
            self.angles.append(reading.state.part_angle)
        self.angles.append(reading.state.part_angle)


@pytest.fixture
def history():
    """A mode that the code does not know: ``full`` and the last two part angles, registered for one test."""
    mode = interface.register(interface.FULL.extend(
        "last_two_part_angles",
        Term("previous_part_angle", "deg", SCALE_ANGLE, lambda r: r.memory[LastTwoPartAngles].angles[0]),
        Term("part_angle", "deg", SCALE_ANGLE, lambda r: r.memory[LastTwoPartAngles].angles[1]),
        memories=(LastTwoPartAngles,),
    ))
    yield mode
    interface.unregister(mode.name)


def replay(actions, seen):
    def policy(obs):
        seen.append(obs)
        return actions[len(seen) - 1]
    return policy


def test_a_new_mode_runs_in_the_env_and_on_the_mock_robot_with_only_its_registration(history: Mode):
    actions = [np.array([0.05 * (i % 4) - 0.1, 0.7 + 0.05 * (i % 3)]) for i in range(12)]
    env = PivotEnv(SCENE, observation=history.name, smoothing=LIMITS)
    assert env.observation_space.shape == (history.size,) == (10,)
    obs, _ = env.reset(seed=3, options={"target": 10.0})
    simulated, deployed = [], []
    act = replay(actions, simulated)
    for _ in range(10):
        obs, *_ = env.step(act(obs))
    robot, sensor, joints = mock_robot(SCENE, "1", LIMITS, MockSetup(seed=3))
    DeployLoop(replay(actions, deployed), history.name, SCENE, robot, sensor, joints, Smoother(LIMITS)).run(
        10.0, duration=0.1)
    simulated, deployed = np.array(simulated), np.array(deployed)
    assert len(deployed) == 10 and np.allclose(deployed, simulated, atol=1e-6)
    assert simulated[0, -2] == simulated[0, -1]  # the first step remembers its own angle twice
    assert np.array_equal(simulated[1:, -2], simulated[:-1, -1])  # then the step before's
    assert not np.allclose(simulated[:, -1], simulated[0, -1])  # and the part turned meanwhile
