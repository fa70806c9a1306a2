"""The pivoting task as a gymnasium environment: a backend composed with the task rules."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from pivotctl import ENV_ID, backends, interface, rules
from pivotctl.backends.base import Actuator, State
from pivotctl.errors import InputError
from pivotctl.interface import PolicyInterface
from pivotctl.robots.cell import CellJoints
from pivotctl.robots.limits import RobotLimits, cycles_in_step
from pivotctl.robots.smoother import Smoother
from pivotctl.scene import Part, Scene, load_scene
from pivotctl.specs import check_smoothing
from pivotctl.wrappers import DelayLine, SimEffects


class TargetError(InputError):
    """A target angle outside the configured range."""


class PivotEnv(gym.Env):
    """Pivot a gripped part to a target angle by loosening the grip and swinging the wrist.

    **Action** ``[theta_grp, d_dist]`` in [-1, 1]: the joint-R setpoint over its range +-limit
    (with ``actuator="torque"``, the motor command instead), and the finger closure, -1 fully open
    to +1 fully closed.

    **Observation** (:mod:`pivotctl.interface`): the paper's eq. 2, plus the arm angle, the target and a
    fine copy of the error in the default ``"full"`` mode; the interface also decodes the actions and
    counts the hold, as the deploy loop's does on a robot.

    **Reward** (eq. 3): ``-|error|/100`` outside the success zone, ``-|error|/200`` inside, +10 when
    the zone has been held ``hold_steps`` consecutive steps (the episode then terminates). A drop
    terminates with :func:`pivotctl.rules.drop_reward`, as if the episode's worst error had been
    held to the time limit. Episodes are truncated at ``max_steps``.

    **Reset**: the arm near 0 deg with the part gripped near 0 deg (uniform noise of
    ``init_noise`` deg on both), the grip closed, a target drawn uniformly from the target range
    unless ``options={"target": deg}`` names one.

    :param scene: the cell; the default scene when None.
    :param part: catalog name of the part held.
    :param backend: simulator name (see :func:`backends.names`).
    :param actuator: ``"position"`` (a P servo on R, as on industrial robots) or ``"torque"``.
    :param target_range: (min, max) target in degrees; the scene's task range when None.
    :param observation: a registered observation mode (:data:`pivotctl.interface.MODES`).
    :param init_noise: half-width of the uniform perturbation of the initial angles, deg.
    :param smoothing: robot limits to shape the setpoints with, as on the robot (train as you deploy):
        each action becomes a target of :class:`robots.smoother.Smoother`, whose setpoints reach the
        cell once per driver cycle. None (the paper) applies each action at once.
    :param randomize: draw the cell anew at every reset from the scene's ``[randomize]`` ranges
        (part, friction, gains), delay actions by a drawn latency and add noise to the observed
        angles (:class:`pivotctl.wrappers.SimEffects`); for training. Off, the env is the nominal cell.
    :param declared_part: the part the ``part`` observation describes, as an operator declares it to
        deploy, where it may differ from the part held (a cell whose parts are not what the catalog
        says); None describes the part held.
    """

    metadata = {"render_modes": []}

    def __init__(self, scene: Scene | None = None, part: str = "1", backend: str = "mujoco",
                 actuator: Actuator = "position", target_range: tuple[float, float] | None = None,
                 observation: str = "full", init_noise: float = 0.5,
                 smoothing: RobotLimits | None = None, randomize: bool = False,
                 declared_part: Part | None = None) -> None:
        self.scene = scene if scene is not None else load_scene()
        task = self.scene.task
        lo, hi = target_range if target_range is not None else (task.target_min_deg, task.target_max_deg)
        limit = self.scene.arm.joint_limit_deg
        if not -limit <= lo <= hi <= limit:  # lo == hi: a single target
            raise TargetError(f"target range [{lo}, {hi}] must be increasing and within +-{limit} deg")
        self.interface = PolicyInterface(observation, self.scene, actuator)
        """What the policy sees and what its actions command."""
        self.target_range = (float(lo), float(hi))
        self.init_noise = init_noise
        self.sim = backends.make(backend, self.scene, part=part, actuator=actuator)
        self._backend_args = (backend, part, actuator)
        self.part_name = part
        """The catalog name of the part held."""
        self.effects = SimEffects.for_scene(self.scene, part, randomize)
        """What only the simulation adds: the time limit and, randomizing, the drawn cells, latency and noise."""
        self.part = self.scene.part(part)
        """The part held this episode (drawn when randomizing)."""
        self.declared_part = declared_part
        self._pending: DelayLine[tuple[float, float]] = DelayLine(0, (0.0, 1.0))
        """The arm and grip commands on their way to the cell (the action latency)."""
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        bound = interface.OBSERVATION_BOUND
        self.observation_space = gym.spaces.Box(-bound, bound, shape=(self.interface.size,), dtype=np.float32)
        self._hold_steps, self._max_steps = task.hold_steps, task.max_steps
        self.target = 0.0
        self._steps = 0
        self._worst_error = 0.0
        self.state: State | None = None
        """The cell's state after the latest reset or step."""
        self.smoother: Smoother | None = None
        if smoothing is not None:
            check_smoothing(actuator)
            self.smoother, self._joints = Smoother(smoothing), CellJoints(self.scene, part)
            self._cycle_physics_steps = round(smoothing.period / self.scene.sim.physics_dt)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "target" in options:
            self.target = self.check_target(options["target"])
        else:
            self.target = float(self.np_random.uniform(*self.target_range))
        arm0, part0 = self.np_random.uniform(-self.init_noise, self.init_noise, size=2)
        effects, delay = self.effects, 0
        if effects.cells is not None:  # drawn after the target and the start, before the first observation's noise
            self._rebuild(effects.cells.draw(self.np_random))
        if effects.latency is not None:
            delay = effects.latency.draw(self.np_random)
        state = self.state = self.sim.reset(arm_angle=float(arm0), part_angle=float(part0), grip=1.0)
        held = self.interface.actions.action(float(arm0), 1.0) if self.sim.actuator == "position" else (0.0, 1.0)
        self.interface.reset(held)
        self._pending = DelayLine(delay, self.interface.actions.commands(held))  # held until the first actions arrive
        if self.smoother is not None:
            self.smoother.reset(self._joints.from_command(*self.sim.commanded))
        error = rules.angle_error(state.part_angle, self.target)
        self._steps, self._worst_error = 0, abs(error)
        return self._observation(state), self._info(state, error)

    def _rebuild(self, variant: Scene) -> None:
        """This episode's cell: the backend rebuilt from the drawn ``variant``."""
        backend, part, actuator = self._backend_args
        self.sim.close()
        self.sim = backends.make(backend, variant, part=part, actuator=actuator)
        self.part = variant.part(part)

    @property
    def latency(self) -> int:
        """Control steps by which this episode's actions take effect."""
        return self._pending.delay

    def _observation(self, state: State) -> np.ndarray:
        """The observation of ``state`` as the policy observes it (with noise, where randomized), once per reset or step."""
        if self.effects.noise is not None:
            state = self.effects.noise.perturb(state, self.np_random)
        return self.interface.observe(state, self.target, self.declared_part or self.part)

    def step(self, action):
        commands = self._pending.push(self.interface.decode(action))  # those of ``latency`` steps ago
        state = self.state = self._actuate(*commands)
        self._steps += 1
        error = rules.angle_error(state.part_angle, self.target)
        hold = self.interface.count(state, error, self.target)
        self._worst_error = max(self._worst_error, abs(error))
        reward = rules.reward(error, self.target, hold, state.held, self._steps, self._worst_error,
                              self._hold_steps, self._max_steps)
        terminated = rules.terminated(hold, state.held, self._hold_steps)
        truncated = self.effects.time_limit.truncated(self._steps, terminated)
        return self._observation(state), reward, terminated, truncated, self._info(state, error)

    def _actuate(self, arm: float, grip: float) -> State:
        """Apply the commands for one control step, through the smoother if there is one."""
        if self.smoother is None:
            self.sim.command(arm, grip)
            return self.sim.step()
        self.smoother.set_target(self._joints.from_command(arm, grip))
        for _ in range(cycles_in_step(self._steps, self.smoother.limits.period, self.scene.sim.control_dt)):
            self.sim.command(*self._joints.to_command(self.smoother.update()))
            self.sim.advance(self._cycle_physics_steps)
        return self.sim.state()  # once per control step: the cycles in between need no reading

    def check_target(self, target: float) -> float:
        """``target`` as a float, or :class:`TargetError` if it lies outside the target range."""
        lo, hi = self.target_range
        if not lo <= target <= hi:
            raise TargetError(f"target {target} deg is outside the target range [{lo}, {hi}] deg")
        return float(target)

    def _info(self, state: State, error: float) -> dict[str, Any]:
        return {
            "target": self.target, "error": error, "part_angle": state.part_angle, "arm_angle": state.arm_angle,
            "hold": self.interface.hold, "success": self.interface.succeeded, "dropped": not state.held,
        }

    def close(self) -> None:
        self.sim.close()


gym.register(id=ENV_ID, entry_point=PivotEnv)
