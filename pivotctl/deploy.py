"""The deploy loop: a trained policy pivots a part on a robot, through the driver interface.

Every driver cycle the loop sends one setpoint from the smoother and waits for the next cycle.
Every control step (a whole number of cycles) it first reads the measured joints from the driver
and the part from its sensor, builds the observation the policy was trained on, and gives the
policy's action to the smoother as its new target. The success rules are the env's: the hold
counts control steps in the zone, and the run ends once it reaches the hold time.

It ends on success, timeout, a dropped part, a fault (the driver's protective stop, a policy that
returns NaN, a smoother failure) or Ctrl-C; in every case the smoother brakes the setpoints to a
stand-still, where the robot can still follow them, and the driver is stopped.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

import backends
from backends.base import State
from pivotctl import rules
from pivotctl.policy import PolicyError
from pivotctl.recording import Pose, RolloutTrace
from pivotctl.scene import Part, Scene
from robots.cell import CellJoints
from robots.driver import Driver, DriverFault
from robots.limits import JOINTS, RobotLimits
from robots.mock import MockDriver
from robots.sensor import MockPartSensor, PartSensor
from robots.smoother import Smoother, SmootherError

Policy = Callable[[np.ndarray], np.ndarray]
"""Maps an observation to an action in [-1, 1]^2."""
BRAKE_TIME = 2.0
"""Longest the setpoints may take to come to rest at the end, s."""


@dataclass
class DeployReport:
    """What a deploy run did."""

    outcome: str
    """success, timeout, dropped, fault or interrupted."""
    target: float
    final_error: float | None
    """theta_part - theta_tgt at the end (at success: when the hold completed), deg."""
    time_to_success: float | None
    """Seconds from the first setpoint until the hold completed."""
    control_steps: int
    cycles: int
    setpoints: dict[str, dict[str, float]]
    """Per joint: the largest velocity, acceleration and jerk of the streamed setpoints (finite
    differences at the driver's cycle) and the limits."""
    timing: dict[str, float]
    """Compute time per cycle (median, p99, max, microseconds), of which the smoother's; cycles over budget."""
    faults: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class MockSetup:
    """How the mock robot and its part sensor behave."""

    plant: str = "mujoco"
    """The backend that simulates the robot and the part."""
    realtime: bool = False
    latency: int = 0
    """Cycles from a setpoint's arrival to its effect."""
    joint_noise: float = 0.0
    """Standard deviation of the measured joint R angle, deg."""
    sensor_noise: float = 0.0
    """Standard deviation of the part sensor's angle, deg."""
    sensor_delay: int = 0
    """Cycles by which the part sensor lags."""
    watchdog: int = 50
    """Cycles without a setpoint before the controller stops the robot."""
    seed: int = 0
    """Seeds the initial perturbation (as the env's reset with this seed) and the noise."""


def mock_robot(scene: Scene, part: str, limits: RobotLimits, setup: MockSetup,
               init_noise: float = 0.5) -> tuple[MockDriver, MockPartSensor, CellJoints]:
    """A mock robot holding ``part``, perturbed at start as the env's reset with the same seed perturbs it."""
    plant = backends.make(setup.plant, scene, part=part)
    arm0, part0 = np.random.default_rng(setup.seed).uniform(-init_noise, init_noise, size=2)
    plant.reset(arm_angle=float(arm0), part_angle=float(part0), grip=1.0)
    joints = CellJoints(scene, part)
    robot = MockDriver(plant, limits, joints, latency=setup.latency, noise=math.radians(setup.joint_noise),
                       realtime=setup.realtime, watchdog=setup.watchdog, seed=setup.seed)
    sensor = MockPartSensor(robot, noise=setup.sensor_noise, delay=setup.sensor_delay, seed=setup.seed + 1)
    return robot, sensor, joints


class DeployLoop:
    """Drive ``driver`` with ``policy`` until the part reaches ``target`` or something ends the run.

    :param policy: the trained policy (obs -> action).
    :param observation: the observation mode the policy was trained with.
    :param scene: the cell the policy was trained on (joint ranges, control step, hold time).
    :param driver: a connected-to-be position-streaming robot.
    :param sensor: where the part is in the gripper.
    :param joints: conversions between the task's units and the driver's joint vector.
    :param smoother: shapes the setpoints; None streams the policy's setpoints as they are (a real
        controller refuses them).
    :param trace: records each control step, with the arm angle commanded (the policy's target),
        smoothed (the setpoint streamed) and measured; ``part_pose`` gives the part's pose for its 3D view.
    :param part: the part held, as the operator declares it: a policy with the ``part`` observation
        sees its mass and size.
    """

    def __init__(self, policy: Policy, observation: rules.ObservationMode, scene: Scene, driver: Driver,
                 sensor: PartSensor, joints: CellJoints, smoother: Smoother | None, trace: RolloutTrace | None = None,
                 part_pose: Callable[[], Pose] | None = None, part: Part | None = None) -> None:
        self.policy, self.observation, self.scene, self.part = policy, observation, scene, part
        self.trace, self.part_pose = trace, part_pose
        self.driver, self.sensor, self.joints, self.smoother = driver, sensor, joints, smoother
        self.limits: RobotLimits = driver.limits
        self.cycles_per_step = round(scene.sim.control_dt / self.limits.period)
        self._setpoint = np.zeros(len(JOINTS))
        self._target = np.zeros(len(JOINTS))
        self.sent: list[np.ndarray] = []
        """The setpoints streamed, after the held one the stream started from."""
        self.compute_times: list[float] = []
        """Per cycle, seconds from the cycle's start to its setpoint's write."""
        self.smoother_times: list[float] = []
        """Per cycle, seconds the smoother took."""

    def run(self, target: float, duration: float) -> DeployReport:
        """Pivot to ``target`` (deg) within ``duration`` seconds."""
        scene, task = self.scene, self.scene.task
        start = self.driver.connect()
        if self.smoother is not None:
            self.smoother.reset(start.commanded)  # seeded from the held setpoint once; then it follows itself
        self._setpoint = start.commanded.copy()
        self._target = start.commanded.copy()
        self.sent = [start.commanded.copy()]
        steps, hold, error, outcome, faults = 0, 0, None, "timeout", []
        try:
            for step in range(math.ceil(duration / scene.sim.control_dt) + 1):
                state = self._observe()
                self._record(step, state, target)
                error = rules.angle_error(state.part_angle, target)
                if step > 0:
                    hold = rules.next_hold(hold, error, target) if state.held else 0
                if not state.held:
                    outcome = "dropped"
                    break
                if rules.succeeded(hold, task.hold_steps):
                    outcome = "success"
                    break
                if step * scene.sim.control_dt >= duration:
                    break
                self._act(rules.observation(state, target, self.observation, self.part))
                for _ in range(self.cycles_per_step):
                    self._cycle()
                steps = step + 1
        except (DriverFault, PolicyError, SmootherError) as exc:
            outcome, faults = "fault", [str(exc)]
        except KeyboardInterrupt:
            outcome = "interrupted"
        faults += [f for f in self._brake_and_stop() if f not in faults]
        if self.trace is not None:
            self.trace.close()
        return DeployReport(
            outcome=outcome, target=target, final_error=error,
            time_to_success=steps * scene.sim.control_dt if outcome == "success" else None,
            control_steps=steps, cycles=len(self.sent) - 1, setpoints=self._setpoint_stats(),
            timing=self._timing(), faults=faults, notes=self._notes())

    def _observe(self) -> State:
        """The state record the policy's observation is built from: joints from the driver, the part from its sensor."""
        joints, part = self.driver.read(), self.sensor.read()
        return State(time=joints.time, arm_angle=math.degrees(joints.position[0]),
                     arm_velocity=math.degrees(joints.velocity[0]), finger_opening=self.joints.opening(joints.position[1]),
                     part_angle=part.angle, part_velocity=part.velocity, held=part.held)

    def _record(self, step: int, state: State, target: float) -> None:
        if self.trace is None:
            return
        pose = self.part_pose() if self.part_pose else ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        arm = {"arm_commanded": math.degrees(self._target[0]), "arm_smoothed": math.degrees(self._setpoint[0]),
               "arm_measured": state.arm_angle}
        self.trace.add(step, state, target, pose, arm=arm)

    def _act(self, obs: np.ndarray) -> None:
        action = np.asarray(self.policy(obs), dtype=float)
        if action.shape != (2,) or not np.isfinite(action).all():
            raise PolicyError(f"the policy returned {action.tolist()}, not two finite numbers; the robot holds")
        arm, grip = np.clip(action, -1.0, 1.0)
        target = self.joints.from_command(arm * self.scene.arm.joint_limit_deg, (grip + 1.0) / 2.0)
        self._target = target
        if self.smoother is None:
            self._setpoint = target
        else:
            self.smoother.set_target(target)

    def _cycle(self) -> None:
        """Send this cycle's setpoint and wait for the next cycle."""
        begin = time.perf_counter()
        if self.smoother is not None:
            self._setpoint = self.smoother.update()
            self.smoother_times.append(time.perf_counter() - begin)
        self.driver.write(self._setpoint)
        self.compute_times.append(time.perf_counter() - begin)
        self.sent.append(self._setpoint)
        self.driver.wait()

    def _brake_and_stop(self) -> list[str]:
        """Bring the setpoints to rest within the limits, then stop the driver; the faults met on the way."""
        faults = []
        try:
            if self.smoother is not None:
                self.smoother.hold()
                for _ in range(round(BRAKE_TIME / self.limits.period)):
                    if self.smoother.at_rest:
                        break
                    self._setpoint = self.smoother.update()
                    self.driver.write(self._setpoint)
                    self.sent.append(self._setpoint)
                    self.driver.wait()
        except (DriverFault, SmootherError) as exc:
            faults.append(str(exc))
        finally:
            self.driver.stop()
        return faults

    def _setpoint_stats(self) -> dict[str, dict[str, float]]:
        sent, dt = np.array(self.sent), self.limits.period
        stats = {}
        for i, name in enumerate(JOINTS):
            limits = self.limits.joints[name]
            stats[name] = {
                "max_velocity": _peak(np.diff(sent[:, i]) / dt), "limit_velocity": limits.max_velocity,
                "max_acceleration": _peak(np.diff(sent[:, i], 2) / dt**2), "limit_acceleration": limits.max_acceleration,
                "max_jerk": _peak(np.diff(sent[:, i], 3) / dt**3), "limit_jerk": limits.max_jerk,
            }
        return stats

    def _timing(self) -> dict[str, float]:
        compute = np.array(self.compute_times) * 1e6
        smoothing = np.array(self.smoother_times) * 1e6
        period_us = self.limits.period * 1e6

        def percentiles(values: np.ndarray, prefix: str) -> dict[str, float]:
            if not len(values):
                return {}
            return {f"{prefix}median_us": float(np.median(values)), f"{prefix}p99_us": float(np.percentile(values, 99)),
                    f"{prefix}max_us": float(values.max())}

        overruns = int((compute > period_us).sum())
        return {"period_us": period_us, **percentiles(compute, ""), **percentiles(smoothing, "smoother_"),
                "overruns": overruns, "overrun_share": overruns / max(len(compute), 1),
                "late_cycles": getattr(self.driver, "late_cycles", 0)}

    def _notes(self) -> list[str]:
        if self.smoother is None:
            return ["no smoothing: the policy's setpoints were streamed as they are"]
        notes = []
        if self.smoother.clamped:
            notes.append(f"{self.smoother.clamped} targets clamped into the joint limits less the margin")
        if self.smoother.rejected:
            notes.append(f"{self.smoother.rejected} non-finite targets rejected")
        return notes


def _peak(values: np.ndarray) -> float:
    return float(np.abs(values).max()) if len(values) else 0.0
