"""pivotctl deploy: the policy in closed loop through the driver interface, as trained, and safe when it fails."""

import dataclasses
import json
import math
import shutil
import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from pivotctl import rules
from pivotctl.cli import app
from pivotctl.deploy import BRAKE_TIME, DeployLoop, MockSetup, mock_robot
from pivotctl.policy import LearnedPolicy, load_policy
from pivotctl.robots.cell import CellJoints
from pivotctl.robots.driver import Driver, JointState
from pivotctl.robots.limits import RobotLimits, cell_limits
from pivotctl.robots.sensor import PartReading, PartSensor
from pivotctl.robots.smoother import Smoother
from pivotctl.rollout import rollout
from pivotctl.rules import success_band
from pivotctl.runs import EnvSpec
from pivotctl.scene import load_scene, scene_to_dict
from pivotctl.scripted import SMOOTHED, ScriptedController

runner = CliRunner()
EXAMPLE = str(Path(__file__).parents[2] / "examples" / "policy-deploy")
"""The example policy to deploy, trained through ruckig as it is deployed."""
SCENE = load_scene()
LIMITS = cell_limits(SCENE)


@pytest.fixture(autouse=True)
def sigint_as_in_a_terminal():
    """SIGINT with Python's own handler, as in a terminal: a shell without job control starts background
    jobs with SIGINT ignored, and deploy leaves an ignored signal ignored, so a suite run that way would
    never see the Ctrl-C these tests press."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def loop(policy, setup: MockSetup | None = None, limits: RobotLimits = LIMITS):
    robot, sensor, joints = mock_robot(SCENE, "1", limits, setup or MockSetup())
    return DeployLoop(policy, "full", SCENE, robot, sensor, joints, Smoother(limits)), robot


def scripted(target: float):
    controller = ScriptedController(SCENE, "1", SMOOTHED)
    controller.reset(target)
    return controller.act


@pytest.mark.parametrize(("target", "limits"), [(-30.0, LIMITS), (15.0, LIMITS),
                                               (20.0, dataclasses.replace(LIMITS, period=0.004))])  # EGM's 250 Hz
def test_deploy_in_lock_step_is_the_smoothed_env_step_for_step(target, limits):
    deployed, _ = loop(scripted(target), MockSetup(seed=4), limits)
    report = deployed.run(target, duration=40.0)
    env = EnvSpec(scene=scene_to_dict(SCENE), smoothing=limits.to_dict()).make()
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

    def __init__(self, limits: RobotLimits = LIMITS):
        self.limits, self.received = limits, []
        self.stopped_after: int | None = None
        """How many setpoints had arrived when stop was called."""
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
        self.stopped_after = len(self.received)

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


def full_speed(fail_at: int | None = None, failure: Callable[[], None] | None = None):
    """A policy that swings the arm to its limit and half opens the gripper; ``failure()`` at call ``fail_at``."""
    calls = []

    def policy(obs):
        calls.append(obs)
        if len(calls) == fail_at:
            failure()
        return np.array([1.0, 0.0])

    policy.calls = calls
    return policy


def assert_braked(driver: RecordingDriver, moving: bool = True):
    """The stream that reached ``driver`` ends at rest within the limits, and the driver was stopped after it."""
    limits, dt = driver.limits, driver.limits.period
    stream = np.array([driver.read().commanded, *driver.received])
    stream = np.concatenate([stream, stream[-1:].repeat(3, axis=0)])  # then the robot holds the last setpoint
    assert driver.stopped_after == len(driver.received)
    assert np.isfinite(stream).all()
    assert (stream >= limits.array("lower")).all() and (stream <= limits.array("upper")).all()
    for order, name in ((1, "max_velocity"), (2, "max_acceleration"), (3, "max_jerk")):
        if len(stream) > order:
            peak = np.abs(np.diff(stream, order, axis=0)).max(axis=0) / dt**order
            assert (peak <= limits.array(name) * (1 + 1e-6)).all(), name
    if moving:  # it braked from speed, not from a stand-still
        assert np.abs(np.diff(stream[:, 0])).max() / dt > 0.2 * limits.joints["R"].max_velocity


def boom():
    raise RuntimeError("boom")


def test_a_part_reading_that_is_not_finite_is_a_fault_the_policy_never_sees():
    class FailingSensor(StillPart):
        reads = 0

        def read(self):
            self.reads += 1
            return PartReading(angle=math.nan, velocity=0.0, held=True) if self.reads > 6 else super().read()

    policy, driver = full_speed(), RecordingDriver()
    report = DeployLoop(policy, "full", SCENE, driver, FailingSensor(), CellJoints(SCENE, "1"), Smoother(LIMITS)).run(
        30.0, duration=1.0)
    assert report.outcome == "fault" and report.faults == ["part sensor: ReadingError: the part reading nan deg at 0.0 "
                                                           "deg/s is not finite"]
    assert len(policy.calls) == 6 and all(np.isfinite(obs).all() for obs in policy.calls)
    assert_braked(driver)


def test_a_policy_that_raises_is_a_fault_and_the_robot_brakes():
    driver = RecordingDriver()
    report = DeployLoop(full_speed(5, boom), "full", SCENE, driver, StillPart(), CellJoints(SCENE, "1"),
                        Smoother(LIMITS)).run(30.0, duration=1.0)
    assert report.outcome == "fault" and report.faults == ["policy: RuntimeError: boom"] and report.control_steps == 4
    assert_braked(driver)


def test_a_network_that_cannot_take_the_observation_is_a_fault():
    learned = load_policy(EXAMPLE)  # trained on the full observation; fed the paper's, which is shorter
    assert rules.observation_size("paper") != rules.observation_size(learned.spec.observation)
    robot, sensor, joints = mock_robot(SCENE, "1", LIMITS, MockSetup())
    report = DeployLoop(learned.act, "paper", SCENE, robot, sensor, joints, Smoother(LIMITS)).run(30.0, duration=1.0)
    assert report.outcome == "fault" and len(report.faults) == 1 and report.faults[0].startswith("policy: ")
    assert robot.stopped and robot.fault is None and report.cycles == 0


def test_ruckig_failing_on_extreme_limits_is_a_fault_and_the_robot_stays_at_rest():
    # A wrist limited to 1e-12 rad/s (and /s^2, /s^3) passes the limits' checks, but ruckig cannot plan any move with it.
    crawl = dataclasses.replace(LIMITS.joints["R"], max_velocity=1e-12, max_acceleration=1e-12, max_jerk=1e-12)
    limits = dataclasses.replace(LIMITS, joints=LIMITS.joints | {"R": crawl})
    driver = RecordingDriver(limits)
    report = DeployLoop(full_speed(), "full", SCENE, driver, StillPart(), CellJoints(SCENE, "1"), Smoother(limits)).run(
        30.0, duration=1.0)
    assert report.outcome == "fault" and len(report.faults) == 1 and report.faults[0].startswith("smoother: ")
    assert len(report.faults[0].splitlines()) == 1
    assert_braked(driver, moving=False)


def test_a_driver_write_that_raises_is_a_fault_and_the_brake_goes_on_from_what_was_sent():
    class FlakyDriver(RecordingDriver):
        writes = 0

        def write(self, setpoint):
            self.writes += 1
            if self.writes == 25:
                raise OSError("connection reset by peer")
            super().write(setpoint)

    driver = FlakyDriver()
    report = DeployLoop(full_speed(), "full", SCENE, driver, StillPart(), CellJoints(SCENE, "1"), Smoother(LIMITS)).run(
        30.0, duration=1.0)
    assert report.outcome == "fault" and report.faults == ["driver: OSError: connection reset by peer"]
    assert any("fallback brake" in note for note in report.notes)
    assert_braked(driver)  # the smoother was a cycle ahead of what the robot got; continuing it would jump


def test_the_fallback_brake_takes_over_when_the_smoother_fails_while_braking():
    class FailsToBrake(Smoother):
        def update(self):
            if self.holding:
                raise ValueError("-101 is not a valid Result.")
            return super().update()

    driver = RecordingDriver()
    report = DeployLoop(full_speed(5, boom), "full", SCENE, driver, StillPart(), CellJoints(SCENE, "1"),
                        FailsToBrake(LIMITS)).run(30.0, duration=1.0)
    assert report.outcome == "fault" and report.faults == ["policy: RuntimeError: boom"]
    assert any("smoother failed while braking (ValueError" in note for note in report.notes)
    assert_braked(driver)


def test_a_second_ctrl_c_or_a_sigterm_cannot_cut_the_brake_short():
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    interrupted_at = []

    class SignalledWhileBraking(RecordingDriver):
        def wait(self):
            braked = len(self.received) - interrupted_at[0] if interrupted_at else 0
            if braked in (3, 6):
                signal.raise_signal(signal.SIGINT if braked == 3 else signal.SIGTERM)

    driver = SignalledWhileBraking()

    def ctrl_c():
        interrupted_at.append(len(driver.received))
        signal.raise_signal(signal.SIGINT)

    report = DeployLoop(full_speed(5, ctrl_c), "full", SCENE, driver, StillPart(), CellJoints(SCENE, "1"),
                        Smoother(LIMITS)).run(30.0, duration=1.0)
    assert report.outcome == "interrupted" and report.faults == []
    assert "SIGINT, SIGTERM deferred: the robot braked and stopped first" in report.notes
    assert len(driver.received) - interrupted_at[0] > 6  # the brake went on past both signals
    assert_braked(driver)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers


def test_the_brake_is_bounded_in_time():
    # An arm that takes 2.5 s to reach 0.125 rad/s at 0.05 rad/s^2 needs as long again to stop.
    sluggish = dataclasses.replace(LIMITS.joints["R"], max_acceleration=0.05, max_jerk=10.0)
    limits = dataclasses.replace(LIMITS, joints=LIMITS.joints | {"R": sluggish})
    driver = RecordingDriver(limits)
    report = DeployLoop(full_speed(250, boom), "full", SCENE, driver, StillPart(), CellJoints(SCENE, "1"),
                        Smoother(limits)).run(30.0, duration=5.0)
    assert report.faults == ["policy: RuntimeError: boom",
                             f"brake: not at rest after {BRAKE_TIME:g} s; the driver's stop holds the robot"]
    assert len(driver.received) == 249 * 5 + round(BRAKE_TIME / limits.period) == driver.stopped_after


@pytest.mark.parametrize(("change", "message"), [
    (lambda env: env["scene"]["sim"].update(control_dt=0.02), "control_dt: trained 0.01, requested 0.02"),
    (lambda env: env.update(observation="paper"), "observation: trained 'integral', requested 'paper'"),
], ids=["control_dt", "observation"])
def test_deploy_refuses_a_run_file_whose_env_breaks_the_policy_contract(tmp_path, change, message):
    run_dir = tmp_path / "policy"
    shutil.copytree(EXAMPLE, run_dir)
    run = json.loads((run_dir / "run.json").read_text())
    change(run["env"])
    (run_dir / "run.json").write_text(json.dumps(run))
    result = runner.invoke(app, ["deploy", str(run_dir), "--target", "20"])
    assert result.exit_code == 2 and message in result.stderr and "--ignore-contract" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_deploy_goes_on_against_the_contract_only_when_asked(tmp_path):
    run_dir = tmp_path / "policy"
    shutil.copytree(EXAMPLE, run_dir)
    run = json.loads((run_dir / "run.json").read_text())
    run["env"]["scene"]["sim"]["control_dt"] = 0.02
    (run_dir / "run.json").write_text(json.dumps(run))
    result = runner.invoke(app, ["deploy", str(run_dir), "--target", "20", "--duration", "0.1", "--ignore-contract",
                                 "--json"])
    assert result.exit_code == 1 and json.loads(result.stdout)["outcome"] == "timeout"
    assert result.stderr.startswith("pivotctl: warning: contract differs, going on as asked: control_dt")


def test_a_fault_in_the_cli_is_one_line_and_exit_code_1(monkeypatch):
    calls = []
    policy_type = type(load_policy(EXAMPLE))
    act = policy_type.act

    def failing(self, obs):
        calls.append(obs)
        if len(calls) == 10:
            raise RuntimeError("CUDA error: an illegal memory access was encountered\nsecond line")
        return act(self, obs)

    monkeypatch.setattr(policy_type, "act", failing)
    result = runner.invoke(app, ["deploy", EXAMPLE, "--target", "20", "--json"])
    assert result.exit_code == 1 and json.loads(result.stdout)["outcome"] == "fault"
    assert result.stderr == ("pivotctl: fault: policy: RuntimeError: CUDA error: an illegal memory access was "
                             "encountered second line\n")


def test_deploy_help_says_the_brake_is_bounded_and_ignores_ctrl_c():
    text = " ".join(runner.invoke(app, ["deploy", "--help"], terminal_width=200).stdout.split())
    assert f"the brake takes at most {BRAKE_TIME:g} s and ignores further Ctrl-C" in text


@pytest.mark.parametrize("observation", ["command", "integral"])
def test_a_command_observing_policy_sees_the_action_it_last_sent_as_in_training(observation):
    """In lock-step, deploy and the smoothed env show a policy the same observations, command and error
    integral included."""
    actions = [np.array([0.1 * (i % 5) - 0.2, 0.8 - 0.05 * (i % 3)]) for i in range(12)]

    def replay(seen):
        def policy(obs):
            seen.append(obs)
            return actions[len(seen) - 1]
        return policy

    deployed, simulated = [], []
    robot, sensor, joints = mock_robot(SCENE, "1", LIMITS, MockSetup(seed=2))
    DeployLoop(replay(deployed), observation, SCENE, robot, sensor, joints, Smoother(LIMITS),
               part=SCENE.part("1")).run(10.0, duration=0.1)
    env = EnvSpec(scene=scene_to_dict(SCENE), observation=observation, smoothing=LIMITS.to_dict()).make()
    obs, _ = env.reset(seed=2, options={"target": 10.0})
    act = replay(simulated)
    for _ in range(len(deployed)):
        obs, *_ = env.step(act(obs))
    assert len(deployed) == 10 and np.allclose(np.array(deployed), np.array(simulated), atol=1e-6)
    commands = slice(12, 14)
    assert np.allclose(deployed[1][commands], actions[0]) and deployed[0][13] == 1.0  # the held grip, then the sent action
    if observation == "integral":
        assert deployed[-1][-1] < deployed[0][-1] < 0  # the part short of +10 deg: the integral falls
