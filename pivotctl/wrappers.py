"""What only a simulation adds to the cell: action latency, observation noise, a cell drawn per episode, the time limit.

A real robot brings its own latency and sensor noise; in simulation they are added on purpose (for training,
so that a policy meets them before the robot), and so are a cell drawn anew each episode (domain
randomization) and the time limit of an episode. Each is one small piece here, composed into
:class:`SimEffects` from a scene; :class:`pivotctl.env.PivotEnv` applies them around the policy interface. The
mock robot (:mod:`pivotctl.robots.mock`, :mod:`pivotctl.robots.sensor`) delays and perturbs on its driver cycle
as these pieces do on the control step, which ``tests/pivotctl/test_wrappers.py`` checks. Every random draw
is made from the generator it is given (the env's ``np_random``), in the order the env calls them, so that a
seed gives the same episodes.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from pivotctl import rules
from pivotctl.backends.base import State
from pivotctl.randomization import draw
from pivotctl.scene import Scene

T = TypeVar("T")


class DelayLine(Generic[T]):
    """A delay of ``delay`` pushes: :meth:`push` gives back what went in ``delay`` pushes before (at first, what
    the line was filled with)."""

    def __init__(self, delay: int, fill: T) -> None:
        if delay < 0:
            raise ValueError(f"a delay must be >= 0, got {delay}")
        self._items: deque[T] = deque([fill] * (delay + 1), maxlen=delay + 1)

    @property
    def delay(self) -> int:
        return len(self._items) - 1

    def push(self, value: T) -> T:
        """Put ``value`` in; what is due now."""
        self._items.append(value)
        return self._items[0]


@dataclass(frozen=True)
class ActionLatency:
    """Actions take effect a whole number of control steps late, drawn per episode from 0 to ``latency_max``."""

    latency_max: int

    def draw(self, rng: np.random.Generator) -> int:
        return int(rng.integers(0, self.latency_max + 1))


@dataclass(frozen=True)
class ObservationNoise:
    """Gaussian noise of ``std`` deg on the observed arm and part angles (the cell itself is not perturbed; the
    noisy angles are what the policy's observation, its error integral included, is built from)."""

    std: float

    def perturb(self, state: State, rng: np.random.Generator) -> State:
        arm, part = rng.normal(0.0, self.std, size=2)
        return dataclasses.replace(state, arm_angle=state.arm_angle + arm, part_angle=state.part_angle + part)


@dataclass(frozen=True)
class CellRandomization:
    """A variant of the cell per episode: the part held, friction and gains drawn from the scene's ``[randomize]``
    ranges (:func:`pivotctl.randomization.draw`)."""

    scene: Scene
    part: str

    def draw(self, rng: np.random.Generator) -> Scene:
        return draw(self.scene, self.part, rng)


@dataclass(frozen=True)
class TimeLimit:
    """An episode is cut (truncated, not terminated) after ``max_steps`` control steps, unless it ended first."""

    max_steps: int

    def truncated(self, steps: int, terminated: bool) -> bool:
        return not terminated and rules.truncated(steps, self.max_steps)


@dataclass(frozen=True)
class SimEffects:
    """The simulation-only effects an env applies, each None where it is off."""

    time_limit: TimeLimit
    cells: CellRandomization | None = None
    latency: ActionLatency | None = None
    noise: ObservationNoise | None = None

    @classmethod
    def for_scene(cls, scene: Scene, part: str, randomize: bool) -> SimEffects:
        """The time limit of the scene's task and, with ``randomize`` where the scene's ``[randomize]`` is active,
        its drawn cells, latency and observation noise (none where its noise is 0)."""
        limit = TimeLimit(scene.task.max_steps)
        r = scene.randomize
        if not (randomize and r.active):
            return cls(limit)
        return cls(limit, CellRandomization(scene, part), ActionLatency(r.latency_max),
                   ObservationNoise(r.observation_noise) if r.observation_noise else None)
