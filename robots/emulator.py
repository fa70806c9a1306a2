"""An ABB cell on this machine, for rehearsing a deploy over real sockets: the controller's side of
EGM over a simulated plant, the gripper's Modbus TCP server, and the part sensor's UDP stream, all
on 127.0.0.1 (``pivotctl emulate egm``).

The plant is a :class:`~pivotctl.robots.mock.MockDriver` run in lock-step with the EGM cycles, so the
emulated controller enforces the robot file's limits as the mock does: a target beyond the joint
range or the velocity limit, or one that moves an axis the cell holds, stops the robot, and the
controller then reports RAPID stopped. The gripper moves its finger towards each request at its
speed (the finger's velocity limit at speed 255).

The emulator serves one run after another. A run begins with the first target the PC sends and ends
when the PC has been silent for :data:`END_CYCLES` cycles (deploy has stopped) or the robot stopped;
the cell is then reset to a fresh part in the gripper, perturbed by the next seed, for the next run.
"""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from pivotctl.errors import InputError
from pivotctl.robots.cell import CellJoints
from pivotctl.robots.connections import LOCALHOST, TABLES, Connections
from pivotctl.robots.driver import ProtectiveStop
from pivotctl.robots.egm import EgmController
from pivotctl.robots.gripper import (
    ACTIVATED,
    AT_POSITION,
    GripperCommand,
    GripperServer,
    GripperStatus,
    to_position,
    to_stroke,
)
from pivotctl.robots.limits import RobotLimits
from pivotctl.robots.mock import MockDriver, held_plant
from pivotctl.robots.part_stream import PartMessage, encode
from pivotctl.robots.udp import SEQUENCE_MOD
from pivotctl.scene import Scene

END_CYCLES = 50
"""Cycles of silence from the PC (200 ms at 250 Hz) that end a run: the controller's watchdog."""
HELD_AXIS_TOLERANCE_DEG = 1e-3
"""How far the PC may move an axis the cell holds before the controller stops the robot."""


class EmulatorError(InputError):
    """The emulator cannot run as asked (an address that is not this machine's loopback)."""


@dataclass
class RunReport:
    """One run as the emulated controller saw it."""

    run: int
    seed: int
    cycles: int = 0
    """Cycles from the PC's first target to the run's end (less the silence that ended it)."""
    late_cycles: int = 0
    """Of those, the cycles in which no target came from the PC (each held the last one)."""
    answers_dropped: int = 0
    """The PC's answers the emulated link lost (``--loss``)."""
    round_trip_ms: dict[str, float] = field(default_factory=dict)
    """From each message's sending to its answer's arrival: median, p99 and max, ms."""
    part_angle: float = 0.0
    held: bool = True
    stop: str | None = None
    """Why the robot stopped, if it did (a limit the PC broke), else None: the PC ended the stream."""


class EmulatedCell:
    """The robot axes and the gripper behind the emulated controller, over a plant holding ``part``.

    Implements :class:`~pivotctl.robots.egm.Axes` for the EGM controller and the gripper model for the
    Modbus server; both are called from the controller's thread or the server's, and share only atomic
    reads and writes of whole values.
    """

    def __init__(self, scene: Scene, part: str, plant: str, limits: RobotLimits, connections: Connections,
                 seed: int = 0, loss: float = 0.0, on_run: Callable[[RunReport], None] | None = None) -> None:
        self.scene, self.part, self.plant_name, self.limits = scene, part, plant, limits
        self.pose = np.array(connections.pose(), dtype=float)
        self.axis, self.sign, self.offset = connections.egm.axis - 1, connections.egm.sign, connections.egm.offset_deg
        self.joints = CellJoints(scene, part)
        self.loss, self.on_run = loss, on_run
        self.part_address = (connections.part_sensor.host, connections.part_sensor.port)
        self.runs: list[RunReport] = []
        self.controller: EgmController | None = None
        """Set by :func:`serve`: where the round trips and lost answers are counted."""
        self._rng = np.random.default_rng(seed)
        self._part_socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._part_socket.bind((LOCALHOST, 0))
        self._sequence = 0
        self._seed = seed
        self._reset(seed)

    def _reset(self, seed: int) -> None:
        """A fresh part in the closed gripper, the arm held at its start, perturbed by ``seed``."""
        plant = held_plant(self.plant_name, self.scene, self.part, seed)
        self.robot = MockDriver(plant, self.limits, self.joints, watchdog=END_CYCLES)
        state = self.robot.connect()
        self.current = RunReport(run=len(self.runs) + 1, seed=seed)
        """The run being served (or waiting for the PC's first target)."""
        self._target: float | None = None
        self._sequence_in, self._accepted = 0, None
        """The newest target's sequence number, and that of the last the robot took."""
        self._streaming, self._silent, self._first_trip, self._dropped0 = False, 0, 0, 0
        self._finger = float(state.commanded[1])
        self._command = GripperCommand(position=to_position(self._finger, self.joints.travel))
        self._activated = True
        self._status = self._gripper_status()

    # the EGM controller's side
    def cycle(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """One cycle: the newest target to the robot, the plant advanced, the part reading sent."""
        robot = self.robot
        if self._target is not None and not robot.stopped:
            self._finger = self._finger_towards_request()
            sent = 1 if self._accepted is None else (self._sequence_in - self._accepted) % SEQUENCE_MOD
            self._accepted = self._sequence_in
            try:  # a target lost on the way lets the next one move as far as the PC's stream did meanwhile
                robot.write(np.array([self._target, self._finger]), stream_cycles=max(sent, 1))
            except ProtectiveStop:
                pass  # the robot holds; the messages now report RAPID stopped
        self._silent = 0 if self._target is not None else self._silent + 1
        self._target = None
        robot.wait()
        state = robot.read()
        self._send_part()
        self._status = self._gripper_status()
        if self._streaming:
            self.current.cycles += 1
            if robot.stopped and self._silent >= END_CYCLES:  # after a stop, once the PC has seen it and gone quiet
                self._end_run()
        return self._axes(state.position[0]), self._axes(state.commanded[0]), robot.fault is None

    def target(self, joints: np.ndarray, sequence: int) -> None:
        """The PC's joint target (deg): R for the robot at the next cycle; a held axis moved stops the robot."""
        if not self._streaming:
            self._streaming = True
            trips = self.controller.round_trips if self.controller else ()
            self._first_trip = len(trips)
            self._dropped0 = self.controller.dropped if self.controller else 0
        if len(joints) != len(self.pose):
            self._stop(f"a target of {len(joints)} axes for a robot of {len(self.pose)}")
            return
        moved = [i + 1 for i in range(len(self.pose))
                 if i != self.axis and abs(joints[i] - self.pose[i]) > HELD_AXIS_TOLERANCE_DEG]
        if moved:
            self._stop(f"the target moves axis {moved[0]}, which the cell holds at {self.pose[moved[0] - 1]:g} deg")
            return
        self._target = math.radians((joints[self.axis] - self.offset) / self.sign)
        self._sequence_in = sequence

    def _stop(self, reason: str) -> None:
        if not self.robot.stopped:
            self.robot.protective_stop(reason, raise_=False)

    def _axes(self, r: float) -> np.ndarray:
        axes = self.pose.copy()
        axes[self.axis] = self.sign * math.degrees(r) + self.offset
        return axes

    def _end_run(self) -> None:
        report, robot = self.current, self.robot
        fault = robot.fault or ""
        ended_by_silence = "watchdog" in fault  # the PC stopped streaming, as deploy does at its end
        report.cycles -= self._silent
        report.late_cycles = max(robot.late_cycles - (END_CYCLES if ended_by_silence else 0), 0)
        report.stop = None if ended_by_silence else fault.removeprefix("protective stop: ")
        state = robot.plant_state()
        report.part_angle, report.held = state.part_angle, state.held
        if self.controller is not None:
            trips = np.array(list(self.controller.round_trips)[self._first_trip:]) * 1000
            if len(trips):
                report.round_trip_ms = {"median": float(np.median(trips)), "p99": float(np.percentile(trips, 99)),
                                        "max": float(trips.max())}
            report.answers_dropped = self.controller.dropped - self._dropped0
        self.runs.append(report)
        robot.close()
        if self.on_run is not None:
            self.on_run(report)
        self._reset(self._seed + len(self.runs))

    def _send_part(self) -> None:
        state = self.robot.plant_state()
        self._sequence += 1
        if self._rng.random() < self.loss:
            return
        message = PartMessage(self._sequence, time.monotonic(), state.part_angle, state.part_velocity, state.held)
        try:
            self._part_socket.sendto(encode(message), self.part_address)
        except OSError:  # nothing listening: the PC has not started
            pass

    # the gripper's side
    def on_command(self, command: GripperCommand) -> None:
        """A request over Modbus: rACT cleared resets the gripper; set again, it activates, ending open."""
        if not command.activate:
            self._activated = False
        elif not self._activated:
            self._activated = True
            self._command = GripperCommand(position=0)
            return
        if command.go:
            self._command = command

    def status(self) -> GripperStatus:
        return self._status

    def _finger_towards_request(self) -> float:
        """The finger's setpoint moved towards the request by the gripper's speed for one cycle."""
        if not self._activated:
            return self._finger
        wanted = to_stroke(self._command.position, self.joints.travel)
        step = self.limits.joints["finger"].max_velocity * self._command.speed / 255 * self.limits.period
        return float(np.clip(wanted, self._finger - step, self._finger + step))

    def _gripper_status(self) -> GripperStatus:
        measured = to_position(float(self.robot.read().position[1]), self.joints.travel)
        requested = self._command.position
        moving = abs(to_stroke(requested, self.joints.travel) - self._finger) > 1e-9
        at = abs(measured - requested) <= 2
        state = 0 if moving else AT_POSITION if at else (2 if measured < requested else 1)
        return GripperStatus(activation=ACTIVATED if self._activated else 0, object=state, fault=0,
                             requested=requested, position=measured, current=0, go=self._command.go)

    def close(self) -> None:
        self.robot.close()
        self._part_socket.close()


def check_loopback(connections: Connections) -> None:
    """The emulator plays the cell on this machine only: every address in ``connections`` must be 127.0.0.1."""
    for name in TABLES:
        host = getattr(connections, name).host
        if host != LOCALHOST:
            raise EmulatorError(f"the emulator runs on 127.0.0.1 only; the robot file's [{name}] host is {host}")


def serve(cell: EmulatedCell, connections: Connections, realtime: bool, jitter: float, loss: float, seed: int,
          should_stop: Callable[[], bool], on_ready: Callable[[], None] | None = None) -> None:
    """Serve ``cell`` as the controller, the gripper and the part sensor until ``should_stop()``; ``on_ready``
    is called once all three are up."""
    check_loopback(connections)
    server = GripperServer(cell, LOCALHOST, connections.gripper.port).start()
    egm = connections.egm
    controller = EgmController((egm.host, egm.port), cell, period=cell.limits.period, realtime=realtime, loss=loss,
                               jitter=jitter, seed=seed)
    cell.controller = controller
    controller.start()
    if on_ready is not None:
        on_ready()
    try:
        while controller.is_alive() and not should_stop():
            controller.join(0.05)
    finally:
        controller.stop()
        server.stop()
        cell.close()
    if controller.error is not None:
        raise controller.error
