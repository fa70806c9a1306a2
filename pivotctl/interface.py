"""The policy interface: what a policy sees and what its actions mean, in one place.

The env (:class:`pivotctl.env.PivotEnv`), the deploy loop (:class:`pivotctl.deploy.DeployLoop`), the
scripted controller and an export's ``policy.json`` all go through it, so that a trained policy meets on
the robot exactly the observations and action meaning it was trained with.

- An **observation mode** (:class:`Mode`) is a list of terms (:class:`Term`: name, unit, scale, and how the
  raw value is read from one :class:`Reading`) and, where a mode remembers something across control steps
  (the error integral, a history), what makes its per-episode memories (:class:`Memory`). :data:`MODES` registers
  them by name; :func:`register` adds one, which is all a new mode needs.
- :class:`PolicyInterface` keeps one episode's state (the action last sent, the mode's memory, the hold
  counter), builds each observation from the readings, decodes each action into arm and gripper commands
  and counts the hold and the success with the task rules of :mod:`pivotctl.rules`.

Angles are in degrees, as in the task rules. Every observation element is its raw value times its scale,
clipped to the term's own bound if it has one and to +-:data:`OBSERVATION_BOUND`, as float32: fixed
scales, so that a policy sees values of order one without running statistics.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any, Protocol

from pivotctl import rules
from pivotctl.backends.base import State
from pivotctl.scene import Part, Scene

if TYPE_CHECKING:
    import numpy as np  # imported where an observation is built, so that the modes' names come without it

OBSERVATION_BOUND = 10.0
"""Scaled observations are clipped to +- this (2000 deg/s, 450 deg), reached only by a falling part."""
SCALE_ANGLE, SCALE_OPENING, SCALE_RATE = 1 / 45, 100.0, 1 / 200
"""Errors, arm angle and target per 45 deg, finger opening in cm, angular velocities per 200 deg/s."""
FINE_ERROR = 3.0
"""Scale of the fine copy of the error in the ``full`` observation: the widest success band, deg."""
ZONE_CLIP = 3.0
"""Bound of the zone-relative error in the ``part`` observation, in zone half-widths."""
SCALE_SIZE = 1 / 0.2
"""Part dimensions per 0.2 m in the ``part`` observation."""
SCALE_INTEGRAL = 1 / 22.5
"""The error integral per 22.5 deg s: the scripted teacher's push, which sums 0.02 deg per degree of error
and 10 ms control step (2 deg per deg s), then reads in the arm angle's units (per 45 deg)."""
INTEGRAL_BOUND = OBSERVATION_BOUND / SCALE_INTEGRAL
"""The error integral is held within +- this, deg s, so that it never winds up beyond what the observation shows."""


class Memory(Protocol):
    """What an observation mode remembers across one episode's control steps."""

    def observe(self, reading: Reading) -> None:
        """Take in this control step's reading, before the mode's terms read it."""


@dataclass(slots=True)
class Reading:
    """What one observation is built from: the cell's readings and the episode's state."""

    state: State
    """The arm and the part as measured (the part from its sensor on a robot)."""
    target: float
    error: float
    """``theta_part - theta_tgt`` of ``state`` (:func:`pivotctl.rules.angle_error`), deg."""
    part: Part | None
    """The part the policy is told it holds; None where the mode does not need it."""
    command: tuple[float, float] | None
    """The action last sent (arm, grip in [-1, 1]); at the start, the held setpoint as an action. None where the
    mode does not need it."""
    control_dt: float
    memory: dict[Any, Memory] = field(default_factory=dict)
    """The mode's memories (:attr:`Mode.memories`), by what made them."""

    def declared_part(self, mode: str) -> Part:
        """The part the policy is told it holds; ValueError where there is none."""
        if self.part is None:
            raise ValueError(f"the {mode!r} observation needs the part held")
        return self.part

    def sent(self, mode: str) -> tuple[float, float]:
        """The action last sent; ValueError where there is none."""
        if self.command is None:
            raise ValueError(f"the {mode!r} observation needs the action last sent")
        return self.command


@dataclass(frozen=True)
class Term:
    """One element of an observation: ``value(reading) * scale``, clipped to +-``bound`` if one is given."""

    name: str
    unit: str
    scale: float
    value: Callable[[Reading], float]
    bound: float | None = None


@dataclass(frozen=True)
class Mode:
    """An observation mode: its terms in order and, if it remembers anything, what makes its per-episode memory."""

    name: str
    terms: tuple[Term, ...]
    memories: tuple[Callable[[], Memory], ...] = ()
    """What makes each of the mode's memories (a class, say), fresh at each episode's start; its terms find them
    in :attr:`Reading.memory` under that same key."""

    @property
    def clips(self) -> tuple[float, ...]:
        """Each element's clip: its term's bound, and never beyond :data:`OBSERVATION_BOUND`."""
        return tuple(OBSERVATION_BOUND if t.bound is None else min(t.bound, OBSERVATION_BOUND) for t in self.terms)

    @cached_property
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The lower and upper clip of each element as arrays, made when first needed: registering a mode (as
        importing this module does) or describing it needs no numpy, so that a command names the modes and
        checks a policy's description without it."""
        import numpy as np

        bounds = np.array(self.clips)
        return -bounds, bounds

    @property
    def size(self) -> int:
        return len(self.terms)

    def extend(self, name: str, *terms: Term, memories: tuple[Callable[[], Memory], ...] = ()) -> Mode:
        """This mode with ``terms`` and ``memories`` appended, under ``name``."""
        return Mode(name, self.terms + terms, self.memories + memories)

    def remember(self) -> dict[Callable[[], Memory], Memory]:
        """Fresh memories for an episode, by what makes them."""
        return {make: make() for make in self.memories}

    def observation(self, reading: Reading) -> np.ndarray:
        """The observation vector of ``reading``: each term scaled, clipped, as float32."""
        import numpy as np

        lower, upper = self._bounds
        values = np.array([term.value(reading) * term.scale for term in self.terms])
        return np.minimum(np.maximum(values, lower), upper).astype(np.float32)

    def layout(self) -> list[dict[str, object]]:
        """What each element is: name, unit of the raw value, the factor that scales it (element = raw x scale,
        then clipped) and the clip, for whoever feeds a policy outside pivotctl (``policy.json``)."""
        return [{"name": t.name, "unit": t.unit, "scale": t.scale, "clip": float(clip)}
                for t, clip in zip(self.terms, self.clips, strict=True)]


class ErrorIntegral:
    """The observed error summed over the episode's control steps (:func:`pivotctl.rules.integrate_error`)."""

    def __init__(self) -> None:
        self.value = 0.0

    def observe(self, reading: Reading) -> None:
        self.value = rules.integrate_error(self.value, reading.error, reading.control_dt, INTEGRAL_BOUND)


MODES: dict[str, Mode] = {}
"""The observation modes by name."""


def register(mode: Mode) -> Mode:
    """Make ``mode`` known by its name (ValueError if the name is taken); ``mode`` itself."""
    if mode.name in MODES:
        raise ValueError(f"observation mode {mode.name!r} is already registered")
    MODES[mode.name] = mode
    return mode


def unregister(name: str) -> None:
    """Forget the mode ``name`` (one a test registered)."""
    del MODES[name]


def find_mode(name: str) -> Mode:
    """The mode registered as ``name``; ValueError naming the known ones otherwise."""
    try:
        return MODES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown observation mode {name!r}; choose from {', '.join(MODES)}") from None


def mode_names() -> tuple[str, ...]:
    """The registered modes' names, in registration order."""
    return tuple(MODES)


def observation_size(name: str) -> int:
    """Length of the observation vector in mode ``name``; ValueError for an unknown mode."""
    return find_mode(name).size


def observation_layout(name: str) -> list[dict[str, object]]:
    """The layout (:meth:`Mode.layout`) of mode ``name``."""
    return find_mode(name).layout()


PAPER = register(Mode("paper", (
    Term("error", "deg", SCALE_ANGLE, lambda r: r.error),
    Term("finger_opening", "m", SCALE_OPENING, lambda r: r.state.finger_opening),
    Term("arm_velocity", "deg/s", SCALE_RATE, lambda r: r.state.arm_velocity),
    Term("part_velocity", "deg/s", SCALE_RATE, lambda r: r.state.part_velocity),
    Term("dropped", "1 if the part is not held", 1.0, lambda r: 0.0 if r.state.held else 1.0),
)))
"""The paper's eq. 2: ``[theta_part - theta_tgt, d_dist, theta_dot_grp, theta_dot_part, drop]``."""
FULL = register(PAPER.extend(
    "full",
    Term("arm_angle", "deg", SCALE_ANGLE, lambda r: r.state.arm_angle),
    Term("target", "deg", SCALE_ANGLE, lambda r: r.target),
    Term("fine_error", "deg, clipped to +-1 after scaling", 1 / FINE_ERROR, lambda r: r.error, bound=1.0),
))
"""``paper`` and three values:

- the arm angle theta_grp: with absolute arm setpoints as actions, a memoryless policy that sees only the
  error cannot tell which setpoint keeps the part where it is;
- the target theta_tgt: the success zone's width depends on it (eq. 4), which the error alone cannot tell
  (the usual goal input of a goal-conditioned policy);
- the error again at the zone's scale, per 3 deg and clipped to +-1: the coarse error spans +-80 deg, and a
  small MLP resolves the last degree far better from this second copy.
"""
PART = register(FULL.extend(
    "part",
    Term("part_mass", "kg", 1.0, lambda r: r.declared_part("part").mass),
    Term("part_length", "m", SCALE_SIZE, lambda r: r.declared_part("part").length),
    Term("part_width", "m", SCALE_SIZE, lambda r: r.declared_part("part").width),
    Term("zone_error", f"half-widths of the success zone, clipped to +-{ZONE_CLIP:g}", 1.0,
         lambda r: r.error / rules.success_band(r.target), bound=ZONE_CLIP),
))
"""``full`` and the held part's mass (kg), length and width (per 0.2 m), so that one policy can adapt to the
part it holds, and the error per half-width of the success zone (clipped to +-3): the zone is 0.3 deg wide at
target 0 and 3 deg at +-40, and where to clamp is one threshold on this value for every target."""
COMMAND = register(PART.extend(
    "command",
    Term("arm_command", "the arm action last sent, in [-1, 1]", 1.0, lambda r: r.sent("command")[0]),
    Term("grip_command", "the grip action last sent, in [-1, 1]", 1.0, lambda r: r.sent("command")[1]),
))
"""``part`` and the action last sent (arm and grip, in [-1, 1]): the setpoint the robot was told to reach,
which the measured joints only approach through the smoother. A controller that holds a clamp, or sums a
push, acts on what it commanded before; without it such behaviour is not a function of the observation,
and a memoryless policy cannot imitate it."""
INTEGRAL = register(COMMAND.extend(
    "integral",
    Term("error_integral", "deg s: the observed error summed over the episode's control steps so far, "
         f"times the control step, held within +-{INTEGRAL_BOUND:g}", SCALE_INTEGRAL,
         lambda r: r.memory[ErrorIntegral].value),
    memories=(ErrorIntegral,),
))
"""``command`` and the integral of the observed error over the episode so far (per 22.5 deg s): the state of
a PI controller. The scripted teacher pushes the arm by a sum of its error until the part breaks free of
friction; a policy that had to rebuild that sum from the command it last sent would need it to a hundredth
of a degree. Given the integral, the push is a plain function of the observation."""

ARM_ACTION = {"position": "arm setpoint / joint limit", "torque": "arm motor command"}
GRIP_ACTION = "finger closure (-1 open, +1 closed)"
OBSERVATION_NORMALIZATION = "none (fixed scales in pivotctl.rules)"
"""How a contract says observations are normalized: these words, which every trained policy's contract holds
and contracts compare as written. A fixed token: the scales have since moved here from :mod:`pivotctl.rules`,
and rewording it would refuse every policy trained before."""


def observation_fields(obs: Sequence[float] | np.ndarray, mode: str | None = None) -> dict[str, float]:
    """The raw value behind each element of an observation vector (element / scale, as far as clipping left it),
    by its term's name: the readings a controller acting on observations reads. ``mode`` defaults to the first
    registered mode of that length (a built-in one where there is one)."""
    if mode is None:
        sized = [m for m in MODES.values() if m.size == len(obs)]
        if not sized:
            raise ValueError(f"no observation mode has {len(obs)} values")
        chosen = sized[0]
    else:
        chosen = find_mode(mode)
    if len(obs) != chosen.size:
        raise ValueError(f"the {chosen.name!r} observation has {chosen.size} values, got {len(obs)}")
    return {term.name: float(value) / term.scale for term, value in zip(chosen.terms, obs, strict=True)}


def observation(state: State, target: float, mode: str = "full", part: Part | None = None,
                command: tuple[float, float] | None = None, error_integral: float | None = None) -> np.ndarray:
    """One observation in ``mode`` outside an episode, given the action last sent and the error integral where
    the mode reads them (ValueError if it does and they are not given; a mode with a memory of another kind
    is observed through a :class:`PolicyInterface`)."""
    chosen = find_mode(mode)
    memory = chosen.remember()
    if set(memory) - {ErrorIntegral}:
        raise ValueError(f"the {mode!r} observation remembers past steps: observe it through a PolicyInterface")
    if ErrorIntegral in memory:
        if error_integral is None:
            raise ValueError(f"the {mode!r} observation needs the error integral")
        memory[ErrorIntegral].value = error_integral
    reading = Reading(state, target, rules.angle_error(state.part_angle, target), part, command, 0.0, memory)
    return chosen.observation(reading)


@dataclass(frozen=True)
class Actions:
    """What an action ``[arm, grip]`` in [-1, 1] commands: the arm setpoint ``arm x joint limit`` deg (the motor
    command itself with the torque actuator) and the grip fraction ``(grip + 1) / 2``, 0 open to 1 closed."""

    arm_scale: float
    """Degrees of arm setpoint per unit of action (the joint limit), or 1 for the torque actuator's command."""

    @classmethod
    def for_scene(cls, scene: Scene, actuator: str = "position") -> Actions:
        return cls(scene.arm.joint_limit_deg if actuator == "position" else 1.0)

    def commands(self, action: tuple[float, float]) -> tuple[float, float]:
        """The arm and grip commands of an action already in [-1, 1]."""
        arm, grip = action
        return arm * self.arm_scale, (grip + 1.0) / 2.0

    def action(self, arm: float, grip: float) -> tuple[float, float]:
        """The action that commands ``arm`` and the grip fraction ``grip`` (the inverse of :meth:`commands`)."""
        return arm / self.arm_scale, 2.0 * grip - 1.0


def clip_action(action: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """``action`` as two floats clipped to [-1, 1]; ValueError if either is not finite."""
    arm, grip = float(action[0]), float(action[1])
    if not (math.isfinite(arm) and math.isfinite(grip)):
        raise ValueError(f"action must be finite, got {action!r}")
    return min(max(arm, -1.0), 1.0), min(max(grip, -1.0), 1.0)


class PolicyInterface:
    """One episode of a policy on the cell: observations built from readings, actions decoded into commands,
    the hold and the success counted.

    :param mode: the observation mode's name (:data:`MODES`).
    :param scene: the cell the policy was trained on: joint limit, control step and hold time.
    :param actuator: ``"position"`` or ``"torque"`` (what the arm action commands).
    """

    def __init__(self, mode: str, scene: Scene, actuator: str = "position") -> None:
        self.mode = find_mode(mode)
        self.actions = Actions.for_scene(scene, actuator)
        self.control_dt, self.hold_steps = scene.sim.control_dt, scene.task.hold_steps
        self.command: tuple[float, float] = (0.0, 1.0)
        """The action last sent (clipped), or the held setpoint as an action before the first."""
        self.hold = 0
        """Consecutive control steps spent in the success zone."""
        self.memory: dict[Any, Memory] = {}
        """The mode's memories of this episode."""

    @property
    def size(self) -> int:
        return self.mode.size

    def reset(self, command: tuple[float, float]) -> None:
        """Start an episode on a cell that holds ``command`` (the held setpoint, as an action)."""
        self.command, self.hold = command, 0
        self.memory = self.mode.remember()

    def observe(self, state: State, target: float, part: Part | None) -> np.ndarray:
        """The observation of ``state`` towards ``target``, once per control step (a mode's memory takes it in)."""
        reading = Reading(state, target, rules.angle_error(state.part_angle, target), part, self.command,
                          self.control_dt, self.memory)
        for memory in self.memory.values():
            memory.observe(reading)
        return self.mode.observation(reading)

    def decode(self, action: Sequence[float] | np.ndarray) -> tuple[float, float]:
        """The arm and grip commands of the policy's ``action``, clipped to [-1, 1] and recorded as sent."""
        self.command = clip_action(action)
        return self.actions.commands(self.command)

    def count(self, state: State, error: float, target: float) -> int:
        """The hold after a control step that left ``state`` at ``error``: one more step in the zone, or 0."""
        self.hold = rules.next_hold(self.hold, error, target) if state.held else 0
        return self.hold

    @property
    def succeeded(self) -> bool:
        return rules.succeeded(self.hold, self.hold_steps)


def contract(mode: str, actuator: str, scene: Scene) -> dict[str, Any]:
    """The observation and action half of a policy's contract (``run.json`` and ``policy.json``)."""
    return {
        "observation": mode,
        "observation_size": observation_size(mode),
        "action": [ARM_ACTION["position" if actuator == "position" else "torque"], GRIP_ACTION],
        "actuator": actuator,
        "control_dt": scene.sim.control_dt,
        "physics_dt": scene.sim.physics_dt,
        "observation_normalization": OBSERVATION_NORMALIZATION,
    }


def action_layout(actuator: str, joint_limit: float) -> list[dict[str, object]]:
    """What each element of an action means, for ``policy.json``."""
    arm = (f"setpoint of joint R = action x {joint_limit:g} deg" if actuator == "position"
           else "motor command of joint R in [-1, 1] (torque actuator)")
    return [{"name": "arm", "range": [-1.0, 1.0], "meaning": arm},
            {"name": "grip", "range": [-1.0, 1.0], "meaning": "finger closure (action + 1) / 2: -1 fully open, +1 closed"}]
