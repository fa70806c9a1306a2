"""A position-controlled electric gripper over Modbus TCP (pymodbus), with the register map of
Robotiq's 2F-85 and 2F-140, and the server side that plays such a gripper (for the emulator and tests).

The register map follows the *Robotiq 2F-85 & 2F-140 Instruction Manual*, section 4 "Control"
(Modbus RTU and TCP). Each register holds two bytes, the first in its high half:

    ========  ======================================================================================
    register  bytes
    ========  ======================================================================================
    1000      robot -> gripper (written with function 16): action request (bit 0 rACT activate, bit 3
              rGTO go to the requested position); reserved
    1001      reserved; rPR position request, 0 open to 255 closed
    1002      rSP speed, 0-255; rFR force, 0-255
    2000      gripper -> robot (read with function 3): gripper status (bit 0 gACT, bit 3 gGTO, bits 4-5
              gSTA activation: 0 reset, 1 activating, 3 done; bits 6-7 gOBJ: 0 moving, 1 stopped on an
              object while opening, 2 while closing, 3 at the requested position); reserved
    2001      gFLT fault (0: none); gPR, the position request echoed
    2002      gPO position, 0-255; gCU motor current, 10 mA per unit
    ========  ======================================================================================

The cell's finger stroke (m, 0 open to the scene's travel closed) maps linearly onto 0-255.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from dataclasses import dataclass
from typing import Protocol

from pivotctl.robots.connections import DEVICE_ID, GRIPPER_PORT, LOCALHOST
from pivotctl.robots.driver import DriverFault

COMMAND, STATUS, REGISTERS = 1000, 2000, 3
ACTIVATED = 3
"""gSTA once activation has completed."""
AT_POSITION = 3
"""gOBJ once the fingers stopped at the requested position."""


# pymodbus logs its errors to stderr when nothing handles them; here they reach the caller as a GripperError.
logging.getLogger("pymodbus").addHandler(logging.NullHandler())


class GripperError(DriverFault):
    """The gripper cannot be reached, answered with an error, or reports a fault."""


@dataclass(frozen=True)
class GripperCommand:
    """The robot's request: position, speed and force, 0-255 each."""

    position: int
    speed: int = 255
    force: int = 255
    activate: bool = True
    go: bool = True

    def to_registers(self) -> list[int]:
        action = int(self.activate) | int(self.go) << 3
        return [action << 8, _byte(self.position), _byte(self.speed) << 8 | _byte(self.force)]

    @classmethod
    def from_registers(cls, registers: list[int]) -> GripperCommand:
        action = registers[0] >> 8
        return cls(position=registers[1] & 0xFF, speed=registers[2] >> 8, force=registers[2] & 0xFF,
                   activate=bool(action & 1), go=bool(action & 8))


@dataclass(frozen=True)
class GripperStatus:
    """The gripper's answer."""

    activation: int
    """gSTA: 0 reset, 1 activating, 3 activated."""
    object: int
    """gOBJ: 0 moving, 1 or 2 stopped on an object (opening, closing), 3 at the requested position."""
    fault: int
    requested: int
    position: int
    current: int
    go: bool = True

    @property
    def activated(self) -> bool:
        return self.activation == ACTIVATED

    def to_registers(self) -> list[int]:
        status = int(self.activation > 0) | int(self.go) << 3 | (self.activation & 3) << 4 | (self.object & 3) << 6
        return [status << 8, _byte(self.fault) << 8 | _byte(self.requested), _byte(self.position) << 8 | _byte(self.current)]

    @classmethod
    def from_registers(cls, registers: list[int]) -> GripperStatus:
        status = registers[0] >> 8
        return cls(activation=status >> 4 & 3, object=status >> 6 & 3, fault=registers[1] >> 8,
                   requested=registers[1] & 0xFF, position=registers[2] >> 8, current=registers[2] & 0xFF,
                   go=bool(status & 8))


def _byte(value: int) -> int:
    if not 0 <= value <= 255:
        raise GripperError(f"a gripper register byte must be 0-255, got {value}")
    return int(value)


def to_position(stroke: float, travel: float) -> int:
    """The 0-255 position of a finger stroke (m, 0 open to ``travel`` closed), clipped to the range."""
    return int(round(255 * min(max(stroke / travel, 0.0), 1.0)))


def to_stroke(position: int, travel: float) -> float:
    """The finger stroke (m) of a 0-255 position."""
    return travel * position / 255


class ModbusGripper:
    """The robot's side: activates the gripper, writes its requests and reads its status, over Modbus TCP."""

    def __init__(self, travel: float, host: str = LOCALHOST, port: int = GRIPPER_PORT, device_id: int = DEVICE_ID,
                 timeout: float = 0.5, speed: int = 255, force: int = 255) -> None:
        from pymodbus.client import ModbusTcpClient

        self.travel, self.device_id, self.host, self.address = travel, device_id, host, f"{host}:{port}"
        self.speed, self.force, self.timeout = speed, force, timeout
        self._client = ModbusTcpClient(host, port=port, timeout=timeout, retries=0)

    def connect(self, activation_timeout: float = 3.0) -> GripperStatus:
        """Connect, and activate the gripper (rACT) unless it is already: activating moves the fingers
        through their stroke, which a gripper already holding the part must not do. Its status, activated."""
        if not self._client.connect():
            raise GripperError(f"cannot reach the gripper at {self.address}; {self._unreachable_hint()}")
        if (status := self.status()).activated:
            return status
        self._write(GripperCommand(position=0, activate=False, go=False))
        self._write(GripperCommand(position=0, activate=True, go=False))
        deadline = time.monotonic() + activation_timeout
        while not (status := self.status()).activated:
            if time.monotonic() > deadline:
                raise GripperError(f"the gripper at {self.address} did not finish activating in {activation_timeout:g} s")
            time.sleep(0.01)
        return status

    def _unreachable_hint(self) -> str:
        """What to try when nothing answers: on this machine, most often the emulator was not started."""
        if self.host == LOCALHOST:
            return ("nothing listens there: to rehearse without a robot, start `pivotctl emulate egm` first "
                    "(with deploy's --robot file, if it has one)")
        return ("is it powered and on this network? To rehearse without a robot, start `pivotctl emulate egm` "
                "and deploy with a robot file on 127.0.0.1")

    def command(self, stroke: float) -> None:
        """Request the finger stroke ``stroke`` (m) at the gripper's ``speed`` and ``force`` (0-255)."""
        self._write(GripperCommand(position=to_position(stroke, self.travel), speed=self.speed, force=self.force))

    def status(self) -> GripperStatus:
        """The gripper's status; :class:`GripperError` if it reports a fault."""
        from pymodbus.exceptions import ModbusException

        try:
            answer = self._client.read_holding_registers(STATUS, count=REGISTERS, device_id=self.device_id)
        except (ModbusException, OSError) as exc:  # OSError: the connection reset
            raise GripperError(f"the gripper at {self.address} did not answer: {exc}") from None
        if answer.isError() or len(answer.registers) != REGISTERS:
            raise GripperError(f"the gripper at {self.address} refused to report its status: {answer}")
        status = GripperStatus.from_registers(answer.registers)
        if status.fault:
            raise GripperError(f"the gripper at {self.address} reports fault {status.fault:#04x}")
        return status

    def stroke(self) -> float:
        """The measured finger stroke, m."""
        return to_stroke(self.status().position, self.travel)

    def _write(self, command: GripperCommand) -> None:
        from pymodbus.exceptions import ModbusException

        try:
            answer = self._client.write_registers(COMMAND, command.to_registers(), device_id=self.device_id)
        except (ModbusException, OSError) as exc:  # OSError: the connection reset
            raise GripperError(f"the gripper at {self.address} did not answer: {exc}") from None
        if answer.isError():
            raise GripperError(f"the gripper at {self.address} refused a request: {answer}")

    def close(self) -> None:
        self._client.close()


class GripperLink:
    """A :class:`ModbusGripper`'s round trips in a thread of their own, so that a gripper slow to answer, or
    one that never does, cannot hold up the control cycle.

    The cycle posts its latest request (:meth:`request`), starts a round trip (:meth:`kick`), may give it a
    bounded time to end (:meth:`settle`) and reads the latest status (:meth:`status`): nothing it calls
    waits on the network longer than it says. Each round trip writes the newest request not yet written
    and reads the status; one runs per kick, or after ``poll`` seconds without one. A status older than
    ``max_age`` seconds is a :class:`GripperError`, as is the error that ended the thread: a gripper that
    stopped answering is not asked again.
    """

    def __init__(self, gripper: ModbusGripper, max_age: float, poll: float) -> None:
        self.gripper, self.max_age, self.poll = gripper, max_age, poll
        self._lock = threading.Condition()
        self._kicks = self._served = 0
        """Kicks so far, and how many of them the last round trip to end had seen at its start."""
        self._wanted: float | None = None
        self._status: GripperStatus | None = None
        self._at = 0.0
        self._error: GripperError | None = None
        self._done, self._kicked = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._run, name="gripper-link", daemon=True)

    def start(self, status: GripperStatus) -> GripperLink:
        """Start the round trips from ``status``, just read (the connected gripper's)."""
        self._status, self._at = status, time.monotonic()
        self._thread.start()
        return self

    def request(self, stroke: float) -> None:
        """Ask for the finger stroke ``stroke`` (m) at the next round trip; it replaces a request not yet written."""
        with self._lock:
            self._wanted = stroke

    def kick(self) -> None:
        """Start a round trip now (once the one under way, if any, has ended)."""
        with self._lock:
            self._kicks += 1
        self._kicked.set()

    def settle(self, timeout: float) -> bool:
        """Wait at most ``timeout`` seconds for a round trip started after the last kick to end; whether one did
        (or the link failed, which :meth:`status` raises)."""
        with self._lock:
            return self._lock.wait_for(lambda: self._served >= self._kicks or self._error is not None, timeout)

    def status(self) -> GripperStatus:
        """The latest status the gripper sent; :class:`GripperError` if it is too old or the gripper failed."""
        with self._lock:
            error, status, age = self._error, self._status, time.monotonic() - self._at
        if error is not None:
            raise error
        if status is None:
            raise GripperError(f"the gripper at {self.gripper.address} is not connected")
        if age > self.max_age:
            raise GripperError(f"the gripper at {self.gripper.address} did not answer for {age * 1000:.0f} ms "
                               f"(at most {self.max_age * 1000:.0f} ms)")
        return status

    def stroke(self) -> float:
        """The finger stroke the latest status measured, m."""
        return to_stroke(self.status().position, self.gripper.travel)

    def _run(self) -> None:
        while not self._done.is_set():
            self._kicked.wait(self.poll)
            self._kicked.clear()
            with self._lock:
                wanted, self._wanted, kicks = self._wanted, None, self._kicks
            try:
                if wanted is not None:
                    self.gripper.command(wanted)
                status = self.gripper.status()
            except GripperError as exc:
                with self._lock:
                    self._error = exc
                    self._lock.notify_all()
                return
            with self._lock:
                self._status, self._at, self._served = status, time.monotonic(), kicks
                self._lock.notify_all()

    def close(self) -> None:
        """End the round trips (waiting for one under way at most ``max_age``) and the connection."""
        self._done.set()
        self._kicked.set()
        if self._thread.is_alive():
            self._thread.join(self.max_age)
        self.gripper.close()


class GripperModel(Protocol):
    """What plays the gripper behind a :class:`GripperServer`."""

    def on_command(self, command: GripperCommand) -> None:
        """The robot wrote a request."""

    def status(self) -> GripperStatus:
        """What the gripper reports now."""


class GripperServer:
    """Serves the register map for ``model`` over Modbus TCP on ``host:port``, in a thread of its own."""

    def __init__(self, model: GripperModel, host: str = LOCALHOST, port: int = GRIPPER_PORT) -> None:
        self.model, self.host, self.port = model, host, port
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="gripper-server", daemon=True)

    def start(self) -> GripperServer:
        """Listen; returns once the port is bound (``port`` is then the one bound, if 0 was asked for)."""
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None or self._server is None:
            raise GripperError(f"cannot serve the gripper on {self.host}:{self.port}: {self._error}")
        return self

    def stop(self) -> None:
        """Stop serving and end the thread (again: nothing)."""
        if self._thread.is_alive() and self._loop is not None and self._server is not None:
            asyncio.run_coroutine_threadsafe(self._server.shutdown(), self._loop).result(5)
            self._thread.join(5)

    def _run(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:  # noqa: BLE001 - reported by start(), which waits for the bind
            self._error = exc
            self._ready.set()

    async def _serve(self) -> None:
        from pymodbus.server import ModbusTcpServer
        from pymodbus.simulator import DataType, SimData, SimDevice

        async def access(function_code: int, start: int, address: int, count: int, registers: list[int],
                         written: list[int] | None) -> None:
            if written is not None and address == COMMAND and len(written) == REGISTERS:
                self.model.on_command(GripperCommand.from_registers(list(written)))
            elif written is None and address == STATUS:
                registers[STATUS - start:STATUS - start + REGISTERS] = self.model.status().to_registers()

        blocks = [SimData(COMMAND, count=REGISTERS, values=0, datatype=DataType.REGISTERS),
                  SimData(STATUS, count=REGISTERS, values=0, datatype=DataType.REGISTERS)]
        server = ModbusTcpServer(SimDevice(id=0, simdata=blocks, action=access), address=(self.host, self.port))
        await server.serve_forever(background=True)
        self._loop, self._server = asyncio.get_running_loop(), server
        self.port = server.transport.sockets[0].getsockname()[1]
        self._ready.set()
        await server.serving
