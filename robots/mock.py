"""A simulated robot behind the driver interface: a backend as plant, and a controller that checks.

The controller behaves as a real one does with streamed setpoints: the first setpoint must continue
from the setpoint it holds, a jump beyond the maximum velocity times the time since the held
setpoint arrived (a cycle, or more after cycles without one), a non-finite value
or a value beyond the joint limits is a protective stop with its reason, a cycle without a new setpoint
holds the last one, and after ``watchdog`` such cycles in a row the robot stops. A stopped robot
holds where it is: the gripper keeps its grip and the arm's servo holds the measured position.

The plant advances one cycle per :meth:`MockDriver.wait` (lock-step), or, with ``realtime``, on the
wall clock: then every cycle boundary that passes before the client's setpoint arrives is a late
cycle.
"""

from __future__ import annotations

import math
import time
from collections import deque

import numpy as np

from pivotctl import backends
from pivotctl.backends.base import Backend, State
from pivotctl.robots.cell import CellJoints
from pivotctl.robots.driver import Driver, DriverFault, JointState, ProtectiveStop
from pivotctl.robots.limits import JOINTS, RobotLimits
from pivotctl.robots.mock_setup import HISTORY
from pivotctl.scene import Scene

_TOLERANCE = 1e-6
"""Relative slack on the velocity and position checks, for rounding in the client's arithmetic."""


def held_plant(backend: str, scene: Scene, part: str, seed: int, init_noise: float = 0.5) -> Backend:
    """A ``backend`` plant holding ``part`` with the grip closed, its arm and part angles perturbed by up to
    ``init_noise`` deg as the env's reset with ``seed`` perturbs them."""
    plant = backends.make(backend, scene, part=part)
    arm0, part0 = np.random.default_rng(seed).uniform(-init_noise, init_noise, size=2)
    plant.reset(arm_angle=float(arm0), part_angle=float(part0), grip=1.0)
    return plant


class MockDriver(Driver):
    """A simulated position-streaming robot.

    :param plant: a reset backend holding the part; the robot's joints are its joint R and fingers.
    :param limits: the limits the controller enforces, and its cycle.
    :param joints: conversions between the plant's units and the joint vector.
    :param latency: cycles from a setpoint's arrival to its effect on the plant.
    :param noise: standard deviation of the measured joint R position, rad.
    :param realtime: run the cycle on the wall clock instead of in lock-step with :meth:`wait`.
    :param watchdog: cycles without a setpoint after which the controller stops the robot.
    :param seed: seed of the measurement noise.
    """

    def __init__(self, plant: Backend, limits: RobotLimits, joints: CellJoints, latency: int = 0, noise: float = 0.0,
                 realtime: bool = False, watchdog: int = 50, seed: int = 0) -> None:
        if latency < 0 or watchdog < 1 or noise < 0:
            raise ValueError("latency and noise must be >= 0 and the watchdog >= 1 cycle")
        self.plant, self.limits, self.joints = plant, limits, joints
        self.realtime, self.watchdog = realtime, watchdog
        self._physics_steps = round(limits.period / plant.scene.sim.physics_dt)
        self._noise = np.array([noise, 0.0])
        self._rng = np.random.default_rng(seed)
        self._lower, self._upper = limits.array("lower"), limits.array("upper")
        self._step = limits.array("max_velocity") * limits.period
        self._states: deque[State] = deque([plant.state()], maxlen=HISTORY)
        self._stroke_velocity = 0.0
        held = joints.from_command(*plant.commanded)
        self._queue = deque([held] * (latency + 1), maxlen=latency + 1)
        self._pending: np.ndarray | None = None
        self._streaming = self._connected = False
        self._missed = 0
        self._deadline = 0.0
        self.cycles = 0
        """Cycles the plant has run since connect."""
        self.late_cycles = 0
        """Cycles, while streaming, that passed without a new setpoint (each held the last one)."""
        self.fault: str | None = None
        """The reason of the protective stop, once there was one."""
        self.stopped = False

    @property
    def silence(self) -> float | None:
        """The watchdog's cycles on the wall clock in real time; None in lock-step, where a client cannot be late."""
        return self.watchdog * self.period if self.realtime else None

    def connect(self) -> JointState:
        self._connected = True
        self._deadline = time.perf_counter() + self.period
        return self.read()

    def read(self) -> JointState:
        if self.realtime and not self.stopped:
            self._catch_up()
        noisy = self._measured() + self._rng.normal(0.0, 1.0, len(JOINTS)) * self._noise
        state = self._states[-1]
        commanded = self._queue[-1] if self._pending is None else self._pending
        return JointState(time=self.cycles * self.period, position=noisy,
                          velocity=np.array([math.radians(state.arm_velocity), self._stroke_velocity]),
                          commanded=commanded.copy())

    def write(self, setpoint: np.ndarray, stream_cycles: int = 1) -> None:
        """This cycle's setpoint. ``stream_cycles``: the client's cycles since the setpoint held now, when its
        messages say (EGM's sequence numbers do): a setpoint lost on the way lets the next one move as far
        as the client's stream moved in the meantime."""
        if not self._connected:
            raise DriverFault("not connected")
        if self.realtime and not self.stopped:
            self._catch_up()
        if self.fault is not None:
            raise ProtectiveStop(self.fault)
        if self.stopped:
            raise DriverFault("streaming has ended (stop was called)")
        setpoint = np.asarray(setpoint, dtype=float)
        reason = self._check(setpoint, stream_cycles)
        if reason is not None:
            self.protective_stop(reason)
        self._pending = setpoint
        self._streaming = True

    def wait(self) -> None:
        if self.realtime:
            _sleep_until(self._deadline)
            self._catch_up()
        else:
            self._cycle()

    def stop(self) -> None:
        self._hold_here()
        self.stopped = True

    def close(self) -> None:
        self._connected = False
        self.plant.close()

    def plant_state(self, age: int = 0) -> State:
        """The plant's state ``age`` cycles ago (for the mock's sensors)."""
        return self._states[-1 - min(age, len(self._states) - 1)]

    def _measured(self) -> np.ndarray:
        return self.joints.from_state(self._states[-1])

    def _check(self, setpoint: np.ndarray, stream_cycles: int = 1) -> str | None:
        """The controller's reason to refuse ``setpoint``, if any."""
        if setpoint.shape != (len(JOINTS),) or not np.isfinite(setpoint).all():
            return f"setpoint {setpoint.tolist()} is not a finite vector of {len(JOINTS)} joint positions"
        for i, name in enumerate(JOINTS):
            lo, hi = self._lower[i], self._upper[i]
            slack = _TOLERANCE * (hi - lo)
            if not lo - slack <= setpoint[i] <= hi + slack:
                return f"joint {name} setpoint {setpoint[i]:.6g} is beyond its limits [{lo:.6g}, {hi:.6g}]"
        reference = self._queue[-1] if self._pending is None else self._pending
        jump = np.abs(setpoint - reference)
        cycles = max(1 + self._missed, stream_cycles)  # since the setpoint held now arrived, or was sent
        for i, name in enumerate(JOINTS):
            if jump[i] > self._step[i] * cycles * (1 + _TOLERANCE):
                what = "setpoint jumps" if self._streaming else "first setpoint is"
                return (f"joint {name} {what} {jump[i]:.6g} from the held setpoint, more than max velocity x "
                        f"{'cycle' if cycles == 1 else f'{cycles} cycles'} = {self._step[i] * cycles:.6g}")
        return None

    def _cycle(self) -> None:
        """Run the plant one cycle on the newest setpoint (or the last one held) after the latency."""
        if self._pending is not None:
            self._queue.append(self._pending)
            self._pending, self._missed = None, 0
        else:
            self._queue.append(self._queue[-1])
            if self._streaming and not self.stopped:
                self._missed += 1
                self.late_cycles += 1
        arm, grip = self.joints.to_command(self._queue[0])
        self.plant.command(arm, grip)
        before = self._measured()[1]
        self.plant.advance(self._physics_steps)
        self._states.append(self.plant.state())
        self._stroke_velocity = (self._measured()[1] - before) / self.period
        self.cycles += 1
        if self._streaming and not self.stopped and self._missed >= self.watchdog:
            silence = f"{self._missed} cycles ({self._missed * self.period * 1e3:.0f} ms)"
            self.protective_stop(f"watchdog: no setpoint for {silence}", raise_=False)

    def _catch_up(self) -> None:
        """Run every cycle whose boundary has passed on the wall clock."""
        while time.perf_counter() >= self._deadline:
            self._cycle()
            self._deadline += self.period

    def _hold_here(self) -> None:
        """Hold the measured position from now on: the arm's servo stops there, the grip stays."""
        here = self._measured()
        here[1] = self._queue[-1][1]
        self._pending = None
        self._queue.extend([here] * self._queue.maxlen)

    def protective_stop(self, reason: str, raise_: bool = True) -> None:
        """Stop the robot for ``reason`` and hold (and raise :class:`ProtectiveStop` unless not ``raise_``)."""
        self.fault = f"protective stop: {reason}"
        self.stopped = True
        self._hold_here()
        if raise_:
            raise ProtectiveStop(self.fault)


def _sleep_until(deadline: float) -> None:
    """Wait until ``deadline`` (perf_counter), spinning as real-time loops do.

    Sleeping within a 2 ms cycle lets the core idle and the next cycle start cold: measured here, the
    smoother's median per cycle doubled and 0.3% of the cycles came late. Waits of more than 5 ms
    (a client that stalls) sleep for the most of it.
    """
    remaining = deadline - time.perf_counter()
    if remaining > 5e-3:
        time.sleep(remaining - 2e-3)
    while time.perf_counter() < deadline:
        pass
