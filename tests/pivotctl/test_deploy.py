"""pivotctl deploy: the policy in closed loop through the driver interface, as trained, and safe when it fails."""

import json
import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from pivotctl import rules
from pivotctl.cli import app
from pivotctl.deploy import DeployLoop, MockSetup, mock_robot
from pivotctl.policy import LearnedPolicy
from pivotctl.rollout import rollout
from pivotctl.rules import success_band
from pivotctl.runs import EnvSpec
from pivotctl.scene import load_scene, scene_to_dict
from pivotctl.scripted import SMOOTHED, ScriptedController
from robots.cell import CellJoints
from robots.driver import Driver, JointState
from robots.limits import cell_limits
from robots.sensor import PartReading, PartSensor
from robots.smoother import Smoother

runner = CliRunner()
EXAMPLE = str(Path(__file__).parents[2] / "examples" / "policy-smoothed-part1")
"""The example policy trained with ruckig smoothing, as it is deployed."""
SCENE = load_scene()
LIMITS = cell_limits(SCENE)


def loop(policy, setup: MockSetup | None = None):
    robot, sensor, joints = mock_robot(SCENE, "1", LIMITS, setup or MockSetup())
    return DeployLoop(policy, "full", SCENE, robot, sensor, joints, Smoother(LIMITS)), robot


def scripted(target: float):
    controller = ScriptedController(SCENE, "1", SMOOTHED)
    controller.reset(target)
    return controller.act


@pytest.mark.parametrize("target", [-30.0, 15.0])
def test_deploy_in_lock_step_is_the_smoothed_env_step_for_step(target):
    deployed, _ = loop(scripted(target), MockSetup(seed=4))
    report = deployed.run(target, duration=40.0)
    env = EnvSpec(scene=scene_to_dict(SCENE), smoothing=LIMITS.to_dict()).make()
    simulated = rollout(env, ScriptedController.for_env(env), target, seed=4)
    assert report.outcome == "success" and simulated.success
    assert report.control_steps == simulated.steps and report.final_error == pytest.approx(simulated.final_error, abs=1e-9)


def test_a_policy_that_observes_the_part_sees_the_part_declared_held():
    seen = []

    def policy(obs):
        seen.append(obs)
        return np.array([0.0, 1.0])

    robot, sensor, joints = mock_robot(SCENE, "3", LIMITS, MockSetup())
    part = SCENE.part("3")
    DeployLoop(policy, "part", SCENE, robot, sensor, joints, Smoother(LIMITS), part=part).run(10.0, duration=0.1)
    expected = rules.observation(robot.plant.state(), 10.0, "part", part)[-3:]
    assert len(seen) == 10 and all(np.allclose(obs[-3:], expected) for obs in seen)


def test_the_report_measures_the_stream_against_the_limits():
    report = loop(scripted(25.0))[0].run(25.0, duration=40.0)
    for name, s in report.setpoints.items():
        for kind in ("velocity", "acceleration", "jerk"):
            assert 0 < s[f"max_{kind}"] <= s[f"limit_{kind}"] * (1 + 1e-6), (name, kind)
    assert report.timing["median_us"] > 0 and report.timing["smoother_p99_us"] >= report.timing["smoother_median_us"]
    assert report.cycles >= 5 * report.control_steps


def test_a_stalled_policy_trips_the_watchdog_and_the_robot_holds():
    calls = []

    def stalling(obs):
        calls.append(obs)
        if len(calls) == 20:
            time.sleep(0.3)
        return scripted(30.0)(obs)

    deployed, robot = loop(stalling, MockSetup(realtime=True, watchdog=50))
    report = deployed.run(30.0, duration=5.0)
    assert report.outcome == "fault" and "watchdog: no setpoint for 50 cycles" in report.faults[0]
    held = robot.read().position[0]
    for _ in range(200):
        robot.wait()
    assert robot.read().position[0] == pytest.approx(held, abs=math.radians(1.0))


def test_a_policy_that_returns_nan_stops_the_robot_smoothly():
    calls = []

    def failing(obs):
        calls.append(obs)
        return np.array([math.nan, 0.0]) if len(calls) > 30 else scripted(30.0)(obs)

    deployed, robot = loop(failing)
    report = deployed.run(30.0, duration=5.0)
    assert report.outcome == "fault" and "not two finite numbers" in report.faults[0] and len(report.faults) == 1
    assert robot.fault is None and robot.stopped and deployed.smoother.at_rest  # braked within the limits, no stop


def test_ctrl_c_brakes_and_stops_cleanly():
    calls = []

    def interrupted(obs):
        calls.append(obs)
        if len(calls) == 30:
            signal.raise_signal(signal.SIGINT)
        return scripted(30.0)(obs)

    deployed, robot = loop(interrupted)
    report = deployed.run(30.0, duration=5.0)
    assert report.outcome == "interrupted" and report.faults == []
    assert robot.stopped and robot.fault is None and deployed.smoother.at_rest


@pytest.mark.parametrize("target", [-30.0, -20.0, 15.0, 25.0])
def test_the_example_policy_pivots_on_the_mock_robot_as_eval_predicts(target):
    deployed = runner.invoke(app, ["deploy", EXAMPLE, "--target", str(target), "--seed", "3", "--json"])
    assert deployed.exit_code == 0, deployed.output
    report = json.loads(deployed.stdout)
    assert report["outcome"] == "success" and abs(report["final_error"]) <= success_band(target)
    evaluated = runner.invoke(app, ["eval", EXAMPLE, "--targets", str(target), "--runs", "1", "--seed", "3", "--json"])
    cell = json.loads(evaluated.stdout)["cells"][0]
    assert cell["success_rate"] == 1.0
    assert report["final_error"] == pytest.approx(cell["error_mean"], abs=success_band(target))


def test_unsmoothed_setpoints_are_refused_by_the_controller_with_its_reason():
    result = runner.invoke(app, ["deploy", EXAMPLE, "--target", "20", "--smoothing", "none", "--json"])
    assert result.exit_code == 1
    report = json.loads(result.stdout)
    assert report["outcome"] == "fault" and "protective stop: joint R first setpoint" in report["faults"][0]
    assert "protective stop" in result.stderr


def test_ctrl_c_in_the_cli_exits_130(monkeypatch):
    calls = []
    act = LearnedPolicy.act

    def interrupted(self, obs):
        calls.append(obs)
        if len(calls) == 10:
            signal.raise_signal(signal.SIGINT)
        return act(self, obs)

    monkeypatch.setattr(LearnedPolicy, "act", interrupted)
    result = runner.invoke(app, ["deploy", EXAMPLE, "--target", "20", "--json"])
    assert result.exit_code == 130 and json.loads(result.stdout)["outcome"] == "interrupted"


@pytest.mark.parametrize(("args", "message"), [
    (["missing-run"], "no policy at"),
    ([EXAMPLE, "--target", "55"], "outside the policy's target range"),
    ([EXAMPLE, "--driver", "rtde"], "unknown driver 'rtde'"),
    ([EXAMPLE, "--plant", "gazebo"], "unknown plant 'gazebo'"),
    ([EXAMPLE, "--part", "9"], "unknown part '9'"),
    ([EXAMPLE, "--latency", "-1"], "--latency must be zero or positive"),
])
def test_bad_deploy_input_gets_one_line_and_exit_code_2(args, message):
    result = runner.invoke(app, ["deploy", *args])
    assert result.exit_code == 2 and message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


class RecordingDriver(Driver):
    """A driver that accepts everything and records it: what reaches a robot, with no robot to refuse it."""

    def __init__(self):
        self.limits, self.received = LIMITS, []
        self._held = np.array([0.0, SCENE.gripper.travel])

    def connect(self):
        return self.read()

    def read(self):
        return JointState(time=0.0, position=self._held.copy(), velocity=np.zeros(2), commanded=self._held.copy())

    def write(self, setpoint):
        self.received.append(np.array(setpoint, dtype=float))

    def wait(self):
        pass

    def stop(self):
        pass

    def close(self):
        pass


class StillPart(PartSensor):
    def read(self):
        return PartReading(angle=0.0, velocity=0.0, held=True)


wild = st.floats(allow_nan=True, allow_infinity=True, width=32)
outputs = st.lists(st.one_of(st.tuples(st.floats(-1, 1), st.floats(-1, 1)), st.tuples(wild, wild),
                             st.sampled_from([(1.0, 1.0), (-1.0, -1.0), (50.0, -50.0)])), min_size=1, max_size=30)


@settings(max_examples=100, deadline=None)
@given(actions=outputs)
def test_whatever_the_policy_outputs_the_stream_reaching_the_driver_stays_within_the_limits(actions):
    replay = iter(actions)
    driver = RecordingDriver()
    deployed = DeployLoop(lambda obs: np.array(next(replay, actions[-1]), dtype=float), "full", SCENE, driver, StillPart(),
                          CellJoints(SCENE, "1"), Smoother(LIMITS))
    deployed.run(30.0, duration=0.01 * len(actions))
    stream = np.array([driver.read().commanded, *driver.received])
    assert np.isfinite(stream).all()  # a NaN is a fault: the loop brakes, and no NaN is ever sent
    assert (stream >= LIMITS.array("lower")).all() and (stream <= LIMITS.array("upper")).all()
    for order, name in ((1, "max_velocity"), (2, "max_acceleration"), (3, "max_jerk")):
        if len(stream) > order:
            peak = np.abs(np.diff(stream, order, axis=0)).max(axis=0) / LIMITS.period**order
            assert (peak <= LIMITS.array(name) * (1 + 1e-6)).all(), name  # tolerance: ruckig meets limits to ~1e-11


def test_the_pybullet_plant_runs_the_same_deploy():
    result = runner.invoke(app, ["deploy", EXAMPLE, "--target", "20", "--plant", "pybullet", "--json"])
    report = json.loads(result.stdout)
    assert report["plant"] == "pybullet" and result.exit_code == 0 and report["outcome"] == "success"


def test_deploy_runs_a_policy_that_observes_the_part():
    randomized = str(Path(__file__).parents[2] / "examples" / "policy-randomized")
    result = runner.invoke(app, ["deploy", randomized, "--target", "-20", "--part", "3", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["outcome"] == "success"
