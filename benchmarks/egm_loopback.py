"""EGM over loopback at 250 Hz in real time: the round trip per cycle and the late cycles.

Starts ``pivotctl emulate egm --realtime`` in a process of its own (the controller sends an
``EgmRobot`` message every 4 ms on the wall clock) and runs, as a user does in a second terminal,
``pivotctl deploy POLICY --driver egm --target T`` for each target. The emulator measures each
cycle's round trip, from its message's sending to the arrival of deploy's answer (deploy's work in
between: the message, the gripper's status over Modbus TCP, the part reading, the policy every
control step, ruckig, a gripper request when it changes, the answer), and counts the late cycles, in
which no answer came before the next message. The baseline, measured in the same run against the
same emulator, is a bare EGM echo: a PC that answers each message at once with the held joints.

    python benchmarks/egm_loopback.py [--policy examples/policy-deploy/export] [--plant mujoco] [--loss P] [--jitter MS]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from pivotctl.robots.egm import EgmEndpoint

TARGETS = (-35.0, -20.0, -5.0, 10.0, 25.0, 40.0)
ECHO_CYCLES = 1500
"""Cycles of the bare echo (6 s at 250 Hz)."""


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def echo(port: int, cycles: int) -> None:
    """The bare PC: answer each controller message at once with the joints it planned."""
    endpoint = EgmEndpoint("127.0.0.1", port)
    try:
        for _ in range(cycles):
            feedback = endpoint.receive(1.0)
            if feedback is None:
                raise SystemExit("the emulator stopped sending")
            endpoint.send(feedback.planned, feedback.time_ms)
    finally:
        endpoint.close()


def wait_for_runs(lines: list[str], count: int, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while sum(line.startswith("run ") for line in lines) < count:
        if time.monotonic() > deadline:
            raise SystemExit(f"the emulator ended no run {count} in {timeout:g} s: {lines}")
        time.sleep(0.05)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="examples/policy-deploy/export")
    parser.add_argument("--plant", default="mujoco")
    parser.add_argument("--loss", default="0", help="the emulator's --loss")
    parser.add_argument("--jitter", default="0", help="the emulator's --jitter, ms")
    args = parser.parse_args()
    folder = Path(tempfile.mkdtemp())
    robot = folder / "robot.toml"
    egm_port = free_port(socket.SOCK_DGRAM)
    robot.write_text(f"[egm]\nport = {egm_port}\n[gripper]\nport = {free_port(socket.SOCK_STREAM)}\n"
                     f"[part_sensor]\nport = {free_port(socket.SOCK_DGRAM)}\n")
    emulator = subprocess.Popen([sys.executable, "-m", "pivotctl", "emulate", "egm", "--realtime", "--plant", args.plant,
                                 "--loss", args.loss, "--jitter", args.jitter,
                                 "--robot", str(robot), "--runs", str(len(TARGETS) + 1), "--max-time", "300", "--json"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(line.rstrip() for line in emulator.stderr), daemon=True).start()
    while not any(line.startswith("emulating") for line in lines):
        time.sleep(0.05)
    print(f"machine: {platform.machine()}, python {platform.python_version()}, "
          f"{os.cpu_count()} cores; emulator and deploy in separate processes, real time at 250 Hz, "
          f"loss {args.loss}, jitter {args.jitter} ms")
    echo(egm_port, ECHO_CYCLES)
    wait_for_runs(lines, 1)
    outcomes = []
    for k, target in enumerate(TARGETS):
        deployed = subprocess.run([sys.executable, "-m", "pivotctl", "deploy", args.policy, "--driver", "egm",
                                   "--robot", str(robot), "--target", str(target), "--json"],
                                  capture_output=True, text=True, timeout=120)
        report = json.loads(deployed.stdout)
        outcomes.append((target, report["outcome"], report["time_to_success"]))
        wait_for_runs(lines, k + 2)
    served = json.loads(emulator.communicate(timeout=60)[0])
    runs = served["runs"]
    print(f"{'run':<16}{'outcome':>9}{'cycles':>8}{'late':>6}{'late %':>8}{'rt median':>11}{'rt p99':>9}"
          f"{'rt max':>9}")
    rows = [("bare echo", "-", runs[0])] + [(f"deploy {t:+.0f} deg", o, run)
                                            for (t, o, _), run in zip(outcomes, runs[1:], strict=True)]
    for name, outcome, run in rows:
        trip = run["round_trip_ms"]
        print(f"{name:<16}{outcome:>9}{run['cycles']:>8}{run['late_cycles']:>6}"
              f"{100 * run['late_cycles'] / max(run['cycles'], 1):>7.2f}%{trip['median']:>9.3f}ms{trip['p99']:>7.3f}ms"
              f"{trip['max']:>7.2f}ms")
    deploys = runs[1:]
    cycles = sum(run["cycles"] for run in deploys)
    late = sum(run["late_cycles"] for run in deploys)
    medians = np.array([run["round_trip_ms"]["median"] for run in deploys])
    p99s = np.array([run["round_trip_ms"]["p99"] for run in deploys])
    base = runs[0]["round_trip_ms"]
    print(f"deploy over EGM, {len(deploys)} runs ({sum(o == 'success' for _, o, _ in outcomes)} successes): "
          f"{cycles} cycles, {late} late ({100 * late / max(cycles, 1):.2f}%); round trip median of the runs' "
          f"medians {np.median(medians):.3f} ms, p99 of the runs' p99s {np.median(p99s):.3f} ms (median), "
          f"worst p99 {p99s.max():.3f} ms, against the 4 ms cycle")
    print(f"bare echo: {runs[0]['cycles']} cycles, {runs[0]['late_cycles']} late; round trip median {base['median']:.3f}"
          f" ms, p99 {base['p99']:.3f} ms")
    print(f"ratio deploy / bare echo: median {np.median(medians) / base['median']:.2f}x, "
          f"p99 {np.median(p99s) / base['p99']:.2f}x")


if __name__ == "__main__":
    main()
