"""pivotctl deploy: the policy in closed loop through the driver interface, as trained, and safe when it fails."""

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from pivotctl import interface
from pivotctl.cli import app
from pivotctl.deadline import DeadlineCall, DeadlineMissed
from pivotctl.deploy import BRAKE_TIME, DeployLoop, MockSetup, mock_robot
from pivotctl.policy import LearnedPolicy, load_policy
from pivotctl.robots.cell import CellJoints
from pivotctl.robots.driver import Driver, JointState
from pivotctl.robots.limits import RobotLimits, cell_limits
from pivotctl.robots.mock import MockDriver
from pivotctl.robots.sensor import PartReading, PartSensor
from pivotctl.robots.smoother import Smoother
from pivotctl.rollout import rollout
from pivotctl.rules import success_band
from pivotctl.runs import EnvSpec
from pivotctl.scene import load_scene
from pivotctl.scripted import ScriptedController
from pivotctl.tunings import SMOOTHED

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
    env = EnvSpec(scene=SCENE, smoothing=limits.to_dict()).make()
    simulated = rollout(env, ScriptedController.for_env(env), target, seed=4)
    assert report.outcome == "success" and simulated.success
    assert report.control_steps == simulated.steps and report.final_error == pytest.approx(simulated.final_error, abs=1e-9)


class Watched:
    """A policy as a rollout's controller, keeping every observation it is shown."""

    def __init__(self, act: Callable[[np.ndarray], np.ndarray]) -> None:
        self._act, self.seen = act, []

    def reset(self, target: float) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.seen.append(obs)
        return self._act(obs)


@pytest.mark.parametrize(("target", "part"), [(-20.0, "1"), (30.0, "3")])
def test_the_exported_policy_deploys_in_lock_step_as_it_acts_in_the_smoothed_env_step_for_step(target, part):
    """The ONNX policy (read by pivotctl.policy) sees the same observations on the mock robot as in its env, and
    its actions mean the same there: the same steps to success and the same final error."""
    policy = load_policy(EXPORTED)
    env = dataclasses.replace(policy.spec, part=part).make()
    cell, limits = env.scene, env.smoother.limits
    deployed, simulated = Watched(policy.act), Watched(policy.act)
    robot, sensor, joints = mock_robot(cell, part, limits, MockSetup(seed=4), init_noise=policy.spec.init_noise)
    report = DeployLoop(deployed.act, policy.spec.observation, cell, robot, sensor, joints, Smoother(limits),
                        part=cell.part(part)).run(target, duration=40.0)
    result = rollout(env, simulated, target, seed=4)
    assert report.outcome == "success" and result.success
    assert report.control_steps == result.steps and report.final_error == pytest.approx(result.final_error, abs=1e-9)
    assert len(deployed.seen) == result.steps and np.allclose(deployed.seen, simulated.seen, atol=1e-6)


def test_a_policy_that_observes_the_part_sees_the_part_declared_held():
    seen = []

    def policy(obs):
        seen.append(obs)
        return np.array([0.0, 1.0])

    robot, sensor, joints = mock_robot(SCENE, "3", LIMITS, MockSetup())
    part = SCENE.part("3")
    DeployLoop(policy, "part", SCENE, robot, sensor, joints, Smoother(LIMITS), part=part).run(10.0, duration=0.1)
    expected = interface.observation(robot.plant.state(), 10.0, "part", part)[-3:]
    assert len(seen) == 10 and all(np.allclose(obs[-3:], expected) for obs in seen)


def test_the_report_measures_the_stream_against_the_limits():
    report = loop(scripted(25.0))[0].run(25.0, duration=40.0)
    for name, s in report.setpoints.items():
        for kind in ("velocity", "acceleration", "jerk"):
            assert 0 < s[f"max_{kind}"] <= s[f"limit_{kind}"] * (1 + 1e-6), (name, kind)
    assert report.timing["median_us"] > 0 and report.timing["smoother_p99_us"] >= report.timing["smoother_median_us"]
    assert report.cycles >= 5 * report.control_steps


ARM_RATE = 2
"""Where the observation holds the arm's velocity, per 200 deg/s."""
TOLERANT = 1000
"""A watchdog of 2 s (the cap), for the real-time runs that test something else than a stall: a loaded
machine stalls a process for 100-500 ms at times, past the default watchdog's 100 ms silence."""


def swinging(hang_at: int | None = None, hang: Callable[[], None] | None = None, calls: list | None = None):
    """A policy that swings the arm to its limit with the grip closed; ``hang()`` at call ``hang_at``."""
    calls = [] if calls is None else calls

    def policy(obs):
        calls.append(obs)
        if len(calls) == hang_at:
            hang()
        return np.array([1.0, 1.0])

    return policy


def assert_came_to_rest(deployed: DeployLoop, moving: bool = True):
    """The setpoints the loop sent keep the limits' velocity, acceleration and jerk, and the brake after the
    control cycles brought them to rest within :data:`BRAKE_TIME`; ``moving``: it braked from speed."""
    limits, dt = deployed.limits, deployed.limits.period
    stream = np.array(deployed.sent)
    braking = len(stream) - 1 - len(deployed.compute_times)
    assert 0 <= braking <= round(BRAKE_TIME / dt)
    held = np.concatenate([stream, stream[-1:].repeat(3, axis=0)])  # then the robot holds the last setpoint
    for order, name in ((1, "max_velocity"), (2, "max_acceleration"), (3, "max_jerk")):
        peak = np.abs(np.diff(held, order, axis=0)).max(axis=0) / dt**order
        assert (peak <= limits.array(name) * (1 + 1e-6)).all(), name
    assert np.abs(np.diff(stream[-2:], axis=0)).max() / dt < 1e-3  # at rest at the end
    if moving:  # the last control cycle's setpoint moved fast: the brake started from speed
        brake_start = len(stream) - braking - 1
        speed = abs(stream[brake_start, 0] - stream[brake_start - 1, 0]) / dt
        assert speed > 0.3 * limits.joints["R"].max_velocity


def test_on_the_wall_clock_the_policys_deadline_is_half_the_robots_silence():
    deployed, robot = loop(scripted(30.0), MockSetup(realtime=True))
    assert robot.silence == pytest.approx(0.1) and deployed.deadline == pytest.approx(0.05)
    assert loop(scripted(30.0))[0].deadline == 1.0  # in lock-step: only a hang to catch


def test_a_policy_that_hangs_is_a_fault_at_its_deadline_and_the_arm_brakes_to_rest():
    release = threading.Event()  # never set while the loop runs: the call blocks for good
    deployed, robot = loop(swinging(10, release.wait), MockSetup(realtime=True, watchdog=TOLERANT))
    deployed.deadline = 0.05
    begin = time.monotonic()
    report = deployed.run(30.0, duration=5.0)
    elapsed = time.monotonic() - begin
    assert not deployed.policy_settles(0.0), report  # the call still hangs in its worker thread
    release.set()
    assert report.outcome == "fault" and report.faults == ["policy: DeadlineMissed: no action within 50 ms"]
    assert robot.fault is None and robot.stopped and report.control_steps == 9
    assert len(deployed.compute_times) - 9 * 5 >= 5  # the stream went on while the policy was awaited
    assert_came_to_rest(deployed)  # and the brake continued it from speed
    assert elapsed < 10 * SCENE.sim.control_dt + deployed.deadline + BRAKE_TIME + 0.5


def test_a_policy_slow_only_when_the_arm_is_fast_is_a_fault_and_the_arm_brakes_from_speed():
    def slow_when_fast(obs):
        if abs(obs[ARM_RATE]) * 200 > 90:  # deg/s: half the wrist's top speed
            time.sleep(5.0)
        return np.array([1.0, 1.0])

    deployed, robot = loop(slow_when_fast, MockSetup(realtime=True, watchdog=TOLERANT))
    deployed.deadline = 0.05
    report = deployed.run(30.0, duration=5.0)
    assert report.outcome == "fault" and report.faults == ["policy: DeadlineMissed: no action within 50 ms"]
    assert robot.fault is None and robot.stopped
    assert_came_to_rest(deployed)


def test_an_action_that_comes_late_takes_effect_late_while_the_stream_goes_on():
    calls = []

    def late_at_times(obs):
        calls.append(obs)
        if len(calls) % 4 == 0:
            time.sleep(0.005)  # two and a half cycles, well inside the deadline
        return scripted(30.0)(obs)

    deployed, robot = loop(late_at_times, MockSetup(realtime=True, watchdog=TOLERANT))
    report = deployed.run(30.0, duration=0.5)
    assert report.outcome == "timeout" and report.faults == [] and report.timing["late_actions"] >= len(calls) // 4 - 1
    assert any(note.startswith(f"{report.timing['late_actions']} actions came late") for note in report.notes)
    assert len(deployed.compute_times) == report.control_steps * 5  # every step kept its cycles, late or not


@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_ends_the_run_within_the_brakes_bound_while_the_policy_hangs(stop):
    release, signalled = threading.Event(), []

    def hang():
        signalled.append(time.monotonic() + 0.05)
        threading.Timer(0.05, os.kill, (os.getpid(), stop)).start()
        release.wait()

    deployed, robot = loop(swinging(10, hang), MockSetup(realtime=True, watchdog=TOLERANT))
    deployed.deadline = 60.0  # the signal, not the deadline, ends this run
    report = deployed.run(30.0, duration=5.0)
    ended = time.monotonic()
    release.set()
    assert report.outcome == "interrupted" and report.faults == []
    assert ended - signalled[0] < BRAKE_TIME + 0.3
    assert robot.fault is None and robot.stopped
    assert_came_to_rest(deployed)


def stalling(robot: MockDriver, at_wait: int, gap: float) -> list[int]:
    """Make ``robot``'s ``at_wait``-th wait take ``gap`` s longer, as a process stopped that long; returns
    where the stream was then (the setpoints sent before the gap)."""
    wait, waits, sent_before = robot.wait, [], []

    def stalled():
        waits.append(None)
        if len(waits) == at_wait:
            sent_before.append(robot.cycles)
            time.sleep(gap)
        wait()

    robot.wait = stalled
    return sent_before


def test_a_loop_that_stalls_past_the_robots_silence_streams_no_motion_after_the_gap():
    deployed, robot = loop(swinging(), MockSetup(realtime=True))
    stalling(robot, 60, 0.3)
    report = deployed.run(30.0, duration=5.0)
    assert report.outcome == "fault" and len(report.faults) == 1
    gap = int(re.fullmatch(r"loop: Stall: the loop ran (\d+) ms late, past the robot's 100 ms silence; no motion "
                           r"streamed after it \(the controller stops the robot itself\)", report.faults[0])[1])
    assert 300 <= gap < 400
    assert len(deployed.sent) == 61  # the held setpoint and the 60 before the gap; nothing after it, not even a brake
    assert any(note.startswith("no brake streamed") for note in report.notes) and robot.stopped
    held = robot.read().position[0]
    for _ in range(100):
        robot.wait()
    assert robot.read().position[0] == pytest.approx(held, abs=math.radians(1.0))


def test_a_stall_while_braking_ends_the_brake_and_the_report_gives_both_faults():
    deployed, robot = loop(swinging(15, boom), MockSetup(realtime=True))
    stalling(robot, 14 * 5 + 10, 0.3)  # the tenth cycle of the brake
    report = deployed.run(30.0, duration=5.0)
    assert report.outcome == "fault" and len(report.faults) == 2 and report.faults[0] == "policy: RuntimeError: boom"
    assert report.faults[1].startswith("brake: loop: Stall: the loop ran ")
    assert len(deployed.sent) == 1 + 14 * 5 + 10 and robot.stopped


def test_in_lock_step_a_slow_loop_is_no_stall():
    deployed, robot = loop(scripted(30.0))
    assert robot.silence is None
    stalling(robot, 10, 0.3)
    report = deployed.run(30.0, duration=0.5)
    assert report.outcome == "timeout" and report.faults == []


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
    ([EXAMPLE, "--target", "55"], "target 55.0 deg is outside the target range"),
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

    silence = None  # in lock-step with the loop: wall time does not matter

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
    observed = {term.name for term in interface.find_mode(load_policy(EXAMPLE).spec.observation).terms}
    assert {"part_mass", "part_length", "part_width"} <= observed
    result = runner.invoke(app, ["deploy", EXAMPLE, "--target", "-20", "--part", "3", "--json"])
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
    assert interface.observation_size("paper") != interface.observation_size(learned.spec.observation)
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
    env = EnvSpec(scene=SCENE, observation=observation, smoothing=LIMITS.to_dict()).make()
    obs, _ = env.reset(seed=2, options={"target": 10.0})
    act = replay(simulated)
    for _ in range(len(deployed)):
        obs, *_ = env.step(act(obs))
    assert len(deployed) == 10 and np.allclose(np.array(deployed), np.array(simulated), atol=1e-6)
    commands = slice(12, 14)
    assert np.allclose(deployed[1][commands], actions[0]) and deployed[0][13] == 1.0  # the held grip, then the sent action
    if observation == "integral":
        assert deployed[-1][-1] < deployed[0][-1] < 0  # the part short of +10 deg: the integral falls


ANNOUNCED = """
import sys
from pivotctl.cli import main
from pivotctl.robots.mock import MockDriver

connect = MockDriver.connect


def announced(self):
    state = connect(self)
    print("connected", file=sys.stderr, flush=True)
    return state


MockDriver.connect = announced
sys.argv[0] = "pivotctl"
main()
"""
"""``pivotctl`` with one line on stderr once the mock robot is connected: when the run has begun."""
EXPORTED = f"{EXAMPLE}/export"


@contextlib.contextmanager
def deploy_process(*args: str) -> Iterator[subprocess.Popen]:
    """``pivotctl deploy EXPORTED --driver mock --realtime --json ARGS`` in a process of its own, given once it
    says that the robot is connected (within a minute), and killed at the end if it still runs."""
    process = subprocess.Popen([sys.executable, "-c", ANNOUNCED, "deploy", EXPORTED, "--driver", "mock", "--realtime",
                                "--json", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert select.select([process.stderr], [], [], 60)[0], "deploy did not connect within 60 s"
        assert process.stderr.readline() == "connected\n"
        yield process
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()


def assert_within_limits(report: dict):
    for name, s in report["setpoints"].items():
        for kind in ("velocity", "acceleration", "jerk"):
            assert s[f"max_{kind}"] <= s[f"limit_{kind}"] * (1 + 1e-6), (name, kind)


@pytest.mark.parametrize(("stop", "seed"), [(signal.SIGTERM, 0), (signal.SIGINT, 1), (signal.SIGHUP, 2),
                                            (signal.SIGQUIT, 3)])
@pytest.mark.slow
def test_a_stop_signal_at_a_random_moment_brakes_and_ends_the_command_within_the_brakes_bound(stop, seed):
    with deploy_process("--target", "30", "--duration", "10", "--watchdog", str(TOLERANT)) as process:
        time.sleep(np.random.default_rng(seed).uniform(0.0, 1.2))  # within the run: it needs 1.5 s to succeed
        process.send_signal(stop)
        signalled = time.monotonic()
        out, err = process.communicate(timeout=BRAKE_TIME + 10)
        ended = time.monotonic()
    report = json.loads(out)
    assert process.returncode == 130 and report["outcome"] == "interrupted" and report["faults"] == [], err
    assert ended - signalled < BRAKE_TIME + 1.5  # the brake, the report and the process's exit
    assert_within_limits(report)


@pytest.mark.slow
def test_a_process_stopped_past_the_robots_silence_reports_the_gap_and_streams_no_motion_after_it():
    with deploy_process("--target", "30", "--duration", "10") as process:
        time.sleep(0.3)
        process.send_signal(signal.SIGSTOP)
        time.sleep(0.3)
        process.send_signal(signal.SIGCONT)
        out, err = process.communicate(timeout=BRAKE_TIME + 10)
    report = json.loads(out)
    assert process.returncode == 1 and report["outcome"] == "fault"
    stall = next(fault for fault in report["faults"] if "Stall" in fault)  # first, or first while braking
    assert int(re.search(r"the loop ran (\d+) ms late, past the robot's 100 ms silence", stall)[1]) >= 300
    assert any(note.startswith("no brake streamed") for note in report["notes"])
    assert err.startswith("pivotctl: fault: ") and len(err.splitlines()) == 1
    assert_within_limits(report)


def exported_copy(tmp_path: Path, change: Callable[[dict], None] | None = None, model: bytes | None = None) -> Path:
    """The example's export copied to ``tmp_path``, its ``policy.json`` changed by ``change`` and its model
    replaced by ``model`` (the digest in ``policy.json`` made to match)."""
    folder = tmp_path / "export"
    shutil.copytree(EXPORTED, folder)
    record = json.loads((folder / "policy.json").read_text())
    if change:
        change(record)
    if model is not None:
        (folder / "policy.onnx").write_bytes(model)
        record["onnx"]["sha256"] = hashlib.sha256(model).hexdigest()
    (folder / "policy.json").write_text(json.dumps(record))
    return folder


def wrist_velocity(limit: float) -> Callable[[dict], None]:
    """A change to ``policy.json`` that makes the smoothing it was trained through (its env's, which its
    description repeats) take the wrist up to ``limit`` rad/s."""
    def change(record: dict) -> None:
        record["env"]["smoothing"]["R"].update(max_velocity=limit)
        record["smoothing"] = record["env"]["smoothing"]
    return change


def test_a_contract_claiming_looser_limits_than_the_robots_is_refused(tmp_path):
    folder = exported_copy(tmp_path, wrist_velocity(1000.0))
    for driver in ("mock", "egm"):
        result = runner.invoke(app, ["deploy", str(folder), "--driver", driver, "--target", "20"])
        assert result.exit_code == 2 and len(result.stderr.strip().splitlines()) == 1
        assert "claims R.max_velocity = 1000 rad/s, looser than the robot's 3.14159" in result.stderr


def test_a_contract_with_tighter_limits_streams_within_them(tmp_path):
    folder = exported_copy(tmp_path, wrist_velocity(1.0))
    result = runner.invoke(app, ["deploy", str(folder), "--target", "20", "--duration", "1", "--json"])
    wrist = json.loads(result.stdout)["setpoints"]["R"]
    assert wrist["limit_velocity"] == 1.0 and 0.5 < wrist["max_velocity"] <= 1.0 * (1 + 1e-6)


def looping_model(size: int) -> bytes:
    """An ONNX model of the exported signature (``observation`` [N, size] to ``action`` [N, 2]) whose Loop runs
    2^62 iterations: its first call never returns."""
    from onnx import TensorProto, helper

    body = helper.make_graph(
        [helper.make_node("Identity", ["more"], ["more_out"]), helper.make_node("Add", ["x", "one"], ["x_out"])],
        "body", [helper.make_tensor_value_info("i", TensorProto.INT64, []),
                 helper.make_tensor_value_info("more", TensorProto.BOOL, []),
                 helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 2])],
        [helper.make_tensor_value_info("more_out", TensorProto.BOOL, []),
         helper.make_tensor_value_info("x_out", TensorProto.FLOAT, ["N", 2])],
        [helper.make_tensor("one", TensorProto.FLOAT, [], [1.0])])
    graph = helper.make_graph(
        [helper.make_node("Slice", ["observation", "start", "stop", "axis"], ["first"]),
         helper.make_node("Loop", ["trips", "more", "first"], ["last"], body=body),
         helper.make_node("Tanh", ["last"], ["action"])],
        "hang", [helper.make_tensor_value_info("observation", TensorProto.FLOAT, ["N", size])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["N", 2])],
        [helper.make_tensor("start", TensorProto.INT64, [1], [0]), helper.make_tensor("stop", TensorProto.INT64, [1], [2]),
         helper.make_tensor("axis", TensorProto.INT64, [1], [1]), helper.make_tensor("trips", TensorProto.INT64, [], [2**62]),
         helper.make_tensor("more", TensorProto.BOOL, [], [True])])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()


@pytest.mark.parametrize("args", [[], ["--realtime", "--watchdog", str(TOLERANT)]], ids=["lock-step", "realtime"])
@pytest.mark.slow
def test_an_onnx_graph_that_never_returns_is_cancelled_at_its_deadline_and_deploy_exits(tmp_path, args):
    size = load_policy(EXPORTED).observation_size
    folder = exported_copy(tmp_path, model=looping_model(size))
    begin = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "pivotctl", "deploy", str(folder), "--target", "20", "--json", *args],
                            capture_output=True, text=True, timeout=60)
    report = json.loads(result.stdout)
    fault = "policy: DeadlineMissed: no action within 1000 ms"  # lock-step's; half the 2 s watchdog's silence
    assert result.returncode == 1 and report["faults"] == [fault]
    if args:  # on the wall clock the stream went on, holding where it started, until the deadline
        assert report["cycles"] > 100 and report["setpoints"]["R"]["max_velocity"] == 0.0
    else:
        assert report["cycles"] == 0
    assert result.stderr == f"pivotctl: fault: {fault}\n"
    assert time.monotonic() - begin < 30  # start-up and all: the graph's 2^62 iterations were cut short


def test_a_missed_deadline_cancels_the_onnx_run_in_flight(tmp_path):
    learned = load_policy(exported_copy(tmp_path, model=looping_model(load_policy(EXPORTED).observation_size)))
    inference = DeadlineCall(learned.act, 0.01, learned.cancel, what="action")
    with pytest.raises(DeadlineMissed, match="no action within 10 ms"):
        inference(np.zeros(learned.observation_size))
    begin = time.monotonic()
    while inference.busy and time.monotonic() - begin < 5.0:
        time.sleep(0.001)
    assert not inference.busy  # onnxruntime stopped the Loop between iterations
