"""Hostile input never crashes: a corpus of bad values for every command, option and file type.

Each case runs ``pivotctl`` in this process through :func:`pivotctl.cli.main`, the console script's own
entry point (so click's usage errors take the same path as a user's), in a fresh working folder that
holds the case's input files, and must:

- exit with code 2, printing exactly one line on stderr, starting ``pivotctl: error:``, and no traceback;
- finish within :data:`SECONDS`: an interval timer (``setitimer``) raises :class:`CaseTimeout` in the
  case when it runs out, so a command that would hang fails its case instead of the suite;
- stay within :data:`MEMORY` of extra memory: ``RLIMIT_DATA`` (the data segment and every private
  writable mapping, which is where malloc, numpy and torch allocate) is lowered for the case to what
  the process already uses plus that much, and restored afterwards. An allocation beyond it fails with
  MemoryError inside the command, which then cannot exit cleanly with code 2, so a command that would
  grow without bound fails its case and never the machine; worker processes inherit the limit;
- leave the working folder as it found it: no new, removed or rewritten file or folder.

Cases that a cap refuses (see :mod:`pivotctl.caps`) must be refused before the work starts; within
the time limit means exactly that, since the work they ask for would take hours.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import os
import resource
import shutil
import signal
import sys
import time
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from pivotctl import jsonout
from pivotctl.cli import main

EXAMPLES = Path(__file__).parents[2] / "examples"
SECONDS = 10
"""Longest a case may take, s."""
MEMORY = 2**30
"""Most memory a case may allocate beyond what the process holds when it starts, bytes."""


class CaseTimeout(BaseException):
    """Raised in a case that ran past :data:`SECONDS` (a BaseException, so no ``except Exception`` hides it)."""


@dataclass(frozen=True)
class Outcome:
    code: int | str
    stdout: str
    stderr: str
    seconds: float


def _data_bytes() -> int:
    """The process's data segment and private writable mappings now (Linux), bytes."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmData:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmData in /proc/self/status")


@contextlib.contextmanager
def _guarded() -> Iterator[None]:
    """The time and memory bounds of one case."""
    def timeout(signum: int, frame: object) -> None:
        raise CaseTimeout(f"the case ran past {SECONDS} s")

    previous = signal.signal(signal.SIGALRM, timeout)
    soft, hard = resource.getrlimit(resource.RLIMIT_DATA)
    resource.setrlimit(resource.RLIMIT_DATA, (_data_bytes() + MEMORY, hard))
    signal.setitimer(signal.ITIMER_REAL, SECONDS)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        resource.setrlimit(resource.RLIMIT_DATA, (soft, hard))
        signal.signal(signal.SIGALRM, previous)


def run(args: tuple[str, ...]) -> Outcome:
    """``pivotctl ARGS`` through the console script's entry point, within the time and memory bounds."""
    out, err = io.StringIO(), io.StringIO()
    argv, sys.argv = sys.argv, ["pivotctl", *args]
    start = time.perf_counter()
    code: int | str
    try:
        with _guarded(), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            main()
        code = "returned without SystemExit"
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 0 if exc.code is None else str(exc.code)
    except (Exception, CaseTimeout) as exc:  # what escaped is the case's failure, reported by the test
        code = f"{type(exc).__name__}: {exc}"
    finally:
        sys.argv = argv
    return Outcome(code, out.getvalue(), err.getvalue(), time.perf_counter() - start)


def snapshot(folder: Path) -> dict[str, tuple[bool, int, int]]:
    """Every path under ``folder`` with whether it is a folder, its size and its modification time."""
    return {str(p.relative_to(folder)): (p.is_dir(), p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*"))}


@dataclass(frozen=True)
class Fifo:
    """A named pipe to make (``os.mkfifo``) in place of a file: a plain open of it waits for a writer forever."""


@dataclass(frozen=True)
class Link:
    """A symlink to make in place of a file, to ``target`` (``/dev/zero``: a file that never ends)."""

    target: str


Content = str | bytes | None | Fifo | Link


@dataclass(frozen=True)
class Case:
    """One hostile invocation and the input files it needs in the working folder."""

    args: tuple[str, ...]
    files: dict[str, Content] = field(default_factory=dict)
    """Path -> text or bytes to write, None for a folder, or a :class:`Fifo` or :class:`Link` to make."""
    policy: str | None = None
    """Example policy to copy into ``pol/`` first (its run.json and policy.zip, or its export/ folder)."""
    edit: Callable[[dict], object] | None = None
    """Change to make to ``pol/run.json`` (a function of its parsed content)."""

    def prepare(self, folder: Path) -> None:
        if self.policy is not None:
            source = EXAMPLES / self.policy
            if source.name == "export":
                shutil.copytree(source, folder / "pol")
            else:
                (folder / "pol").mkdir()
                for name in ("run.json", "policy.zip"):
                    shutil.copy(source / name, folder / "pol" / name)
        if self.edit is not None:
            path = folder / "pol" / "run.json"
            run_file = json.loads(path.read_text())
            self.edit(run_file)
            path.write_text(json.dumps(run_file))
        for name, content in self.files.items():
            path = folder / name
            path.parent.mkdir(parents=True, exist_ok=True)
            if path.is_file() or path.is_symlink():
                path.unlink()
            if content is None:
                path.mkdir(exist_ok=True)
            elif isinstance(content, Fifo):
                os.mkfifo(path)
            elif isinstance(content, Link):
                path.symlink_to(content.target)
            elif isinstance(content, bytes):
                path.write_bytes(content)
            else:
                path.write_text(content)


CASES: list = []


def add(*args: str, id: str | None = None, **kwargs) -> None:
    CASES.append(pytest.param(Case(tuple(args), **kwargs), id=id or " ".join(args)[:90]))


POSITION, DEPLOY = "policy-position-part1", "policy-deploy"
BIG = "9" * 5000
"""An integer with more digits than Python converts by default."""
DEEP = "[" * 100_000 + "]" * 100_000
"""Nesting deeper than any parser's recursion."""

# --- command-line values ------------------------------------------------------------------------------------
add("info", "--scene", "missing.toml")
add("info", "--bogus")
add("info", "extra-argument")
add("nosuch")
for seed in ("-1", str(2**32), "9" * 30, "1.5"):
    add("rollout", "--seed", seed)
for target in ("nan", "inf", "-1e309", "abc", "55"):
    add("rollout", "--target", target)
add("rollout", "--backend", "")
add("rollout", "--backend", "gazebo")
add("rollout", "--part", "")
add("rollout", "--part", "9")
add("rollout", "--controller", "")
add("rollout", "--controller", "magic")
add("rollout", "--controller", "policy", id="rollout --controller policy without a POLICY")
add("rollout", "--smoothing", "bogus")
add("rollout", "--controller-scene", "missing.toml")
add("rollout", "--controller-scene", "bad.toml", files={"bad.toml": "[contact\n"}, id="rollout --controller-scene malformed")
add("eval", "--controller", "scripted", "--controller-scene", "big.toml", files={"big.toml": "[contact]\nsliding = 1e999\n"},
    id="eval --controller-scene out of range")
add("rollout", "--robot", "robot.toml", files={"robot.toml": "period = 0.002\n"}, id="rollout --robot without ruckig")

for option, value in (("--envs", "0"), ("--envs", "-1"), ("--envs", "100000"), ("--steps", "0"),
                      ("--steps", "1000000000000"), ("--eval-every", "0"), ("--checkpoint-every", "1000000000000"),
                      ("--eval-runs", "1000000000"), ("--seed", "-1"), ("--seed", str(2**32)),
                      ("--stop-at-success", "nan"), ("--stop-at-success", "2"), ("--eval-parts", ""),
                      ("--eval-parts", ","), ("--eval-parts", "9"), ("--backend", ""), ("--backend", "mujoco,gazebo"),
                      ("--preset", "nope"), ("--actuator", "nope"), ("--observation", "nope"), ("--part", "9")):
    add("train", option, value, "--out", "run")
add("train", "--steps", "100000", "--checkpoint-every", "10", "--out", "run", id="train with 10 000 checkpoints")
add("train", "--steps", "100000", "--eval-every", "10", "--out", "run", id="train with 10 000 evaluations")
add("train", "--smoothing", "ruckig", "--actuator", "torque", "--out", "run")
add("train", "--out", "taken", files={"taken": "a file where the run folder should go"}, id="train --out a file")
add("train", "--out", "/proc/nope/run")
add("train", "--resume", "missing")
add("train", "--resume", "pol", policy=POSITION, id="train --resume a run without checkpoints")
add("train", "--resume", "pol", "--seed", "3", policy=POSITION, id="train --resume with --seed")

add("parity", "--part", "9")
add("parity", "--part", "")

SCRIPTED = ("eval", "--controller", "scripted")
for option, value in (("--parts", ""), ("--parts", ",,,"), ("--parts", "9"), ("--targets=-inf:0:1", None),
                      ("--targets", "nan"), ("--targets", "0:40:1e-9"), ("--targets", "0:1e300:1e-300"),
                      ("--targets", "1:2"), ("--targets", ""), ("--targets", "1e400"), ("--targets", "-50,0"),
                      ("--targets", ",".join(["1"] * 1001)), ("--runs", "0"), ("--runs", "1000000000"),
                      ("--workers", "0"), ("--workers", "1000"), ("--seed", "-1"), ("--seed", str(2**40)),
                      ("--record-every", "0"), ("--min-success", "nan"), ("--min-success", "1.5"),
                      ("--backend", "gazebo"), ("--actuator", "torque"), ("--smoothing", "bogus")):
    add(*SCRIPTED, option, *([value] if value is not None else []),
        id=f"eval scripted {option} {value if value is None or len(value) < 40 else 'a list of 1001 targets'}")
add(*SCRIPTED, "--parts", ",".join(["1"] * 11), "--targets", "-40:40:0.08", id="eval scripted 11 000 cells")
add("eval", "--controller", "magic")
add("eval", id="eval without a POLICY")
add(*SCRIPTED, "--targets", "0", "--runs", "1", "--out", "taken", files={"taken": "a file"}, id="eval --out a file")
add(*SCRIPTED, "--targets", "0", "--runs", "1", "--out", "/proc/nope/out")
add(*SCRIPTED, "--targets", "0", "--runs", "1", "--record", "taken", files={"taken": "a file"}, id="eval --record a file")
add(*SCRIPTED, "--targets", "0", "--runs", "1", "--record", "/proc/nope/rec")

for option, value in (("--latency", "-1"), ("--latency", "1000000000"), ("--sensor-delay", "64"),
                      ("--sensor-delay", "-1"), ("--watchdog", "0"), ("--watchdog", "1000000000"),
                      ("--joint-noise", "nan"), ("--joint-noise", "inf"), ("--sensor-noise", "inf"),
                      ("--sensor-noise", "-1"), ("--duration", "0"), ("--duration", "inf"), ("--duration", "nan"),
                      ("--duration", "1e9"), ("--seed", "-1"), ("--seed", str(2**32)), ("--target", "nan"),
                      ("--target", "90"), ("--part", "9"), ("--driver", "ur"), ("--smoothing", "nope"),
                      ("--plant", "gazebo")):
    add("deploy", "pol", option, value, policy=DEPLOY)
add("deploy", id="deploy without a POLICY")

add("export", "missing")
add("export", "pol", "--out", "taken", policy=POSITION, files={"taken": "a file"}, id="export --out a file")
add("export", "pol", "--out", "/proc/nope/export", policy=POSITION)

# --- output paths -------------------------------------------------------------------------------------------
for command in (("rollout",), ("deploy", "pol")):
    policy = DEPLOY if command[0] == "deploy" else None
    for record, files in (("out.txt", {}), ("/proc/nope/x.rrd", {}), ("dir.rrd", {"dir.rrd": None}),
                          ("file/x.rrd", {"file": "a file"})):
        add(*command, "--record", record, files=files, policy=policy)

RESULTS = {"policy": "scripted", "runs": 1, "seed": 0, "summary": {},
           "cells": [{"backend": "mujoco", "part": "1", "target": 10.0, "runs": 1, "success_rate": 1.0,
                      "drop_rate": 0.0, "error_mean": 0.5, "error_std": 0.1}]}


def results(**cell: object) -> str:
    """An eval results file whose one cell has ``cell``'s values."""
    return json.dumps(RESULTS | {"cells": [RESULTS["cells"][0] | cell]})


add("plot", "missing")
add("plot", "ev", "--out", "fig.txt", files={"ev/results.json": results()})
add("plot", "ev", "--out", "/proc/nope/fig.png", files={"ev/results.json": results()})
add("plot", "ev", "--out", "nodir/fig.png", files={"ev/results.json": results()})
add("plot", "ev", "--out", "dir.png", files={"ev/results.json": results(), "dir.png": None})
add("plot", "ev", "--label", "a", "--label", "b", files={"ev/results.json": results()})
add("plot", "ev", "--part", "9", files={"ev/results.json": results()})
add("plot", "ev", "pol", policy=POSITION, files={"ev/results.json": results()}, id="plot results and a run folder")
for name, text in (("not JSON", "{"), ("a list", "[]"), ("cells a string", json.dumps(RESULTS | {"cells": "x"})),
                   ("no cells", json.dumps(RESULTS | {"cells": []})), ("deep", DEEP), ("huge int", BIG),
                   ("error_mean a string", results(error_mean="abc")), ("error_std negative", results(error_std=-1)),
                   ("target 1e308", results(target=1e308)), ("part a number", results(part=1)),
                   ("no target", json.dumps(RESULTS | {"cells": [{"backend": "mujoco", "part": "1"}]}))):
    add("plot", "ev", "--part", "all" if name == "no cells" else "1", files={"ev/results.json": text},
        id=f"plot results.json {name}")
for name, text in (("garbage", "step,return\nx,y\n"), ("binary", b"\xff\xfe\x00garbage"), ("no columns", "a,b\n1,2\n"),
                   ("a huge field", "step,return\n" + "1" * 200_000 + ",1\n")):
    add("plot", "pol", policy=POSITION, files={"pol/episodes.csv": text}, id=f"plot episodes.csv {name}")

# --- scene TOML ----------------------------------------------------------------------------------------------
SCENES = {
    "malformed": "[gripper\nkp = 1\n", "unknown key": "[gripper]\ngrip = 1.0\n", "unknown table": "[robot]\nx = 1\n",
    "top-level value": "x = 1\n", "a string": '[parts.1]\nlength = "long"\n', "a bool": "[parts.1]\nlength = true\n",
    "a date": "[parts.1]\nlength = 1979-05-27\n", "a list for a number": "[gripper]\nkp = [1.0, 2.0]\n",
    "a number for a list": "[arm]\nbox_size = 0.06\n", "a short list": "[arm]\nbox_size = [0.06, 0.05]\n",
    "a huge int": "[task]\nmax_steps = 1000000000000000000000000000000\n", "a 5000-digit int": f"[task]\nmax_steps = {BIG}\n",
    "an int beyond floats": f"[gripper]\nkp = {'9' * 400}\n", "physics_dt 1e-300": "[sim]\nphysics_dt = 1e-300\n",
    "max_steps 1e12": "[task]\nmax_steps = 1e12\n", "mass 1e-300": "[parts.1]\nmass = 1e-300\n",
    "mass inf": "[parts.1]\nmass = inf\n", "mass 1e999": "[parts.1]\nmass = 1e999\n",
    "length nan": "[parts.1]\nlength = nan\n",
    "negative length": "[parts.1]\nlength = -0.2\n", "zero kp": "[gripper]\nkp = 0\n",
    "time steps 1e300": "[sim]\ncontrol_dt = 1e300\nphysics_dt = 1e299\n", "noslip 1e9": "[sim]\nnoslip_iterations = 1e9\n",
    "settle 1e9": "[sim]\nsettle_time = 1e9\n", "latency_max 1e9": "[randomize]\nlatency_max = 1000000000\n",
    "noise 1e300": "[randomize]\nobservation_noise = 1e300\n", "factor 1e300": "[randomize]\npart_mass = [0.5, 1e300]\n",
    "factor 0": "[randomize]\npart_length = [0.0, 1.0]\n", "reversed range": "[randomize]\nsliding = [2.0, 1.0]\n",
    "gravity up": "[sim]\ngravity = 9.81\n",
    "gravity 1e300": "[sim]\ngravity = -1e300\n", "kp 1e300": "[gripper]\nkp = 1e300\n",
    "box taller than the tool": "[arm]\nbox_size = [0.06, 0.05, 0.2]\n", "parts a list": "parts = [1, 2]\n",
    "a part a number": "[parts]\n1 = 5\n", "a new part half given": "[parts.4]\nlength = 0.1\n",
    "hold_steps 0": "[task]\nhold_steps = 0\n", "hold as long as the episode": "[task]\nhold_steps = 4000\n",
    "targets reversed": "[task]\ntarget_min_deg = 10.0\ntarget_max_deg = -10.0\n",
    "targets beyond the joint": "[task]\ntarget_min_deg = -80.0\n", "joint limit 1e300": "[arm]\njoint_limit_deg = 1e300\n",
    "control_dt not a multiple": "[sim]\ncontrol_dt = 0.005\n",
    "1000 substeps": "[sim]\nphysics_dt = 0.00001\ncontrol_dt = 0.01\n",
    "a 1000 s episode": "[task]\nmax_steps = 100000\n", "grasp below the middle": "[parts.1]\ngrasp_from_top = 0.2\n",
    "grasp below the middle when shrunk": "[randomize]\npart_length = [0.1, 1.0]\n",
    "a fraction of a step": "[task]\nmax_steps = 2.5\n", "deep nesting": f"a = {DEEP}\n",
    "binary": b"\x00\xff\xfe", "over 1 MiB": "# " + "x" * (2**20) + "\n",
}
for name, text in SCENES.items():
    add("info", "--scene", "cell.toml", files={"cell.toml": text}, id=f"info scene {name}")
add("info", "--scene", "cell.toml", files={"cell.toml": None}, id="info scene a folder")
add("info", "--scene", "/dev/zero", id="info scene /dev/zero")
for name in ("physics_dt 1e-300", "max_steps 1e12", "mass 1e-300", "settle 1e9", "box taller than the tool",
             "1000 substeps", "a 1000 s episode", "an int beyond floats"):
    text = SCENES[name]
    add("rollout", "--scene", "cell.toml", files={"cell.toml": text}, id=f"rollout scene {name}")
    add("parity", "--scene", "cell.toml", files={"cell.toml": text}, id=f"parity scene {name}")
    add(*SCRIPTED, "--scene", "cell.toml", files={"cell.toml": text}, id=f"eval scripted scene {name}")
    add("train", "--scene", "cell.toml", "--out", "run", files={"cell.toml": text}, id=f"train scene {name}")
for name in ("mass 1e-300", "time steps 1e300", "a string"):
    add("eval", "pol", "--scene", "cell.toml", policy=POSITION, files={"cell.toml": SCENES[name]},
        id=f"eval policy scene {name}")

# --- robot TOML ----------------------------------------------------------------------------------------------
ROBOTS = {
    "malformed": "period = \n", "unknown key": "speed = 1\n", "unknown joint key": "[R]\nmax_speed = 1\n",
    "period 1e-300": "period = 1e-300\n", "period 1e9": "period = 1e9\n", "period a string": 'period = "fast"\n',
    "period an int beyond floats": f"period = {'9' * 400}\n", "period 5000 digits": f"period = {BIG}\n",
    "velocity 0": "[R]\nmax_velocity = 0\n", "jerk 1e300": "[R]\nmax_jerk = 1e300\n",
    "velocity inf": "[R]\nmax_velocity = inf\n",
    "acceleration 1e-300": "[finger]\nmax_acceleration = 1e-300\n", "lower above upper": "[finger]\nlower = 0.003\n",
    "lower -1e300": "[R]\nlower = -1e300\n", "a joint a number": "R = 5\n", "period not a multiple": "period = 0.003\n",
    "period beyond the control step": "period = 0.02\n",
}
for name, text in ROBOTS.items():
    add("rollout", "--smoothing", "ruckig", "--robot", "robot.toml", files={"robot.toml": text}, id=f"rollout robot {name}")
for name in ("period 1e-300", "jerk 1e300", "malformed", "lower -1e300"):
    for command in (("deploy", "pol"), ("eval", "pol", "--targets", "0"), ("train", "--out", "run")):
        policy = DEPLOY if command[0] == "deploy" else POSITION if command[0] == "eval" else None
        add(*command, "--smoothing", "ruckig", "--robot", "robot.toml", policy=policy,
            files={"robot.toml": ROBOTS[name]}, id=f"{command[0]} robot {name}")
add("deploy", "pol", "--robot", "robot.toml", policy=DEPLOY, files={"robot.toml": None}, id="deploy robot a folder")

# --- the ABB cell: robot file connections, emulate egm, deploy --driver egm -----------------------------------
CONNECTIONS = {
    "egm host a name": '[egm]\nhost = "robot.local"\n', "egm host a number": "[egm]\nhost = 127\n",
    "egm port 0": "[egm]\nport = 0\n", "egm port 70000": "[egm]\nport = 70000\n",
    "egm port a float": "[egm]\nport = 6510.5\n", "egm port a bool": "[egm]\nport = true\n",
    f"egm port {len(BIG)} digits": f"[egm]\nport = {BIG}\n", "egm axis 13": "[egm]\naxis = 13\n",
    "egm sign 0.5": "[egm]\nsign = 0.5\n", "egm offset nan": "[egm]\noffset_deg = nan\n",
    "egm pose too short": "[egm]\npose_deg = [0, 0, 0]\n", "egm pose empty": "[egm]\npose_deg = []\n",
    "egm pose 13 axes": f"[egm]\npose_deg = [{', '.join(['0'] * 13)}]\n",
    "egm pose a string": '[egm]\npose_deg = [0, 0, 0, 0, 0, "x"]\n', "egm silence 1 ms": "[egm]\nsilence_ms = 1\n",
    "egm connect 1e9 s": "[egm]\nconnect_timeout_s = 1e9\n", "egm unknown key": "[egm]\naxes = 6\n",
    "egm a number": "egm = 6510\n", "gripper speed 256": "[gripper]\nspeed = 256\n",
    "gripper device 300": "[gripper]\ndevice_id = 300\n", "gripper timeout 0": "[gripper]\ntimeout_ms = 0\n",
    "part sensor age 0": "[part_sensor]\nmax_age_ms = 0\n", "an unknown table": "[camera]\nport = 1\n",
    "period 2 ms": "period = 0.002\n", "binary": "\x00\xff", "malformed": "[egm\n",
}
for name, text in CONNECTIONS.items():
    add("emulate", "egm", "--robot", "robot.toml", files={"robot.toml": text}, id=f"emulate robot {name}")
    add("deploy", "pol", "--driver", "egm", "--robot", "robot.toml", policy=f"{DEPLOY}/export",
        files={"robot.toml": text}, id=f"deploy egm robot {name}")
add("emulate", "egm", "--robot", "robot.toml", files={"robot.toml": '[gripper]\nhost = "10.0.0.5"\n'},
    id="emulate a host off this machine")
add("deploy", "pol", "--driver", "egm", "--robot", "robot.toml", policy=f"{DEPLOY}/export",
    files={"robot.toml": "[egm]\nsilence_ms = 9\n"}, id="deploy egm silence shorter than 2.5 cycles")
add("emulate", "egm", "--robot", "robot.toml", files={"robot.toml": None}, id="emulate robot a folder")
add("emulate", "egm", "--robot", "missing.toml", id="emulate robot missing")
for option, value in (("--loss", "0.9"), ("--loss", "nan"), ("--loss", "-1"), ("--jitter", "4"), ("--jitter", "nan"),
                      ("--jitter", "-1"), ("--runs", "-1"), ("--runs", BIG), ("--max-time", "1e9"),
                      ("--max-time", "nan"), ("--seed", "-1"), ("--plant", "gazebo"), ("--part", "9"), ("--part", " "),
                      ("--policy", "missing"), ("--scene", "missing.toml")):
    add("emulate", "egm", option, value, id=f"emulate {option} {value[:12]}")
add("emulate", "egm", "--policy", "pol", "--scene", "cell.toml", policy=f"{DEPLOY}/export", files={"cell.toml": ""},
    id="emulate --policy with --scene")
add("emulate", "egm", "--policy", "pol", policy=DEPLOY, files={"pol/policy.zip": b"PK\x03\x04broken"},
    id="emulate --policy corrupt")
add("emulate", "nosuch", id="emulate an unknown cell")
for option, value in (("--latency", "2"), ("--plant", "pybullet"), ("--sensor-noise", "0.1"), ("--sensor-delay", "1"),
                      ("--joint-noise", "0.1"), ("--watchdog", "10"), ("--seed", "5"), ("--realtime", None)):
    add("deploy", "pol", "--driver", "egm", option, *([value] if value else []), policy=f"{DEPLOY}/export",
        id=f"deploy egm with the mock's {option}")
add("deploy", "pol", "--driver", "rtde", policy=f"{DEPLOY}/export", id="deploy an unknown driver")


# --- run.json -----------------------------------------------------------------------------------------------
def setter(*keys: str, value: object) -> Callable[[dict], None]:
    """An edit of a run file that sets the value at ``keys``."""
    def edit(run_file: dict) -> None:
        node = run_file
        for key in keys[:-1]:
            node = node[key]
        node[keys[-1]] = value
    return edit


def dropper(*keys: str) -> Callable[[dict], None]:
    """An edit of a run file that removes the entry at ``keys``."""
    def edit(run_file: dict) -> None:
        node = run_file
        for key in keys[:-1]:
            node = node[key]
        del node[keys[-1]]
    return edit


RUN_EDITS = {
    "no format": dropper("format"), "another format": setter("format", value="pivotctl-run/99"),
    "no env": dropper("env"), "env a string": setter("env", value="x"), "an unknown env field": setter("env", "x", value=1),
    "part a list": setter("env", "part", value=["1"]), "part unknown": setter("env", "part", value="9"),
    "backend a number": setter("env", "backend", value=5), "backend unknown": setter("env", "backend", value="gazebo"),
    "actuator unknown": setter("env", "actuator", value="hydraulic"),
    "observation a number": setter("env", "observation", value=3),
    "observation unknown": setter("env", "observation", value="pid"),
    "observation integral for an 8-input network": setter("env", "observation", value="integral"),
    "target_range strings": setter("env", "target_range", value=["a", "b"]),
    "target_range short": setter("env", "target_range", value=[0.0]),
    "target_range 1e300": setter("env", "target_range", value=[-1e300, 1e300]),
    "init_noise a string": setter("env", "init_noise", value="big"),
    "init_noise 1e300": setter("env", "init_noise", value=1e300),
    "init_noise negative": setter("env", "init_noise", value=-1.0),
    "scene a string": setter("env", "scene", value="x"), "scene a list": setter("env", "scene", value=[1]),
    "max_steps 1e12": setter("env", "scene", "task", "max_steps", value=1e12),
    "physics_dt a string": setter("env", "scene", "sim", "physics_dt", value="fast"),
    "mass 1e-300": setter("env", "scene", "parts", "1", "mass", value=1e-300),
    "mass an int beyond floats": setter("env", "scene", "parts", "1", "mass", value=10**400),
    "smoothing a string": setter("env", "smoothing", value="x"), "smoothing a list": setter("env", "smoothing", value=[1]),
    "smoothing period 1e-300": setter("env", "smoothing", value={"period": 1e-300}),
    "no contract": dropper("contract"), "observation_size a string": setter("contract", "observation_size", value="8"),
    "observation_size 1e30": setter("contract", "observation_size", value=10**30),
    "net_arch huge": setter("config", "net_arch", value=[10**9]),
    "net_arch strings": setter("config", "net_arch", value=["a"]),
    "no config": dropper("config"),
}
for name, edit in RUN_EDITS.items():
    add("eval", "pol", "--targets", "0", "--runs", "1", policy=POSITION, edit=edit, id=f"eval run.json {name}")
for name in ("env a string", "max_steps 1e12", "target_range strings", "init_noise a string", "observation_size a string",
             "observation integral for an 8-input network"):
    add("deploy", "pol", policy=POSITION, edit=RUN_EDITS[name], id=f"deploy run.json {name}")
    add("rollout", "pol", "--controller", "policy", policy=POSITION, edit=RUN_EDITS[name], id=f"rollout run.json {name}")
    add("export", "pol", "--out", "exported", policy=POSITION, edit=RUN_EDITS[name], id=f"export run.json {name}")
for name, text in (("not JSON", "{"), ("empty", ""), ("a list", "[]"), ("binary", b"\xff\xfe\x00"),
                   ("a 5000-digit int", '{"format": "pivotctl-run/1", "seed": ' + BIG + "}"), ("deep", DEEP)):
    for command in (("eval", "pol"), ("deploy", "pol"), ("plot", "pol"), ("train", "--resume", "pol")):
        add(*command, policy=POSITION, files={"pol/run.json": text}, id=f"{command[0]} run.json {name}")
# A run with a checkpoint, so that train --resume reads its config (and refuses it before loading anything).
CHECKPOINTED = {"pol/checkpoints/pivot_1024_steps.zip": (EXAMPLES / POSITION / "policy.zip").read_bytes()}
for name, edit in {"config a string": setter("config", value="x"), "n_envs 1e9": setter("config", "n_envs", value=10**9),
                   "n_envs a string": setter("config", "n_envs", value="32"),
                   "learning_rate null": setter("config", "learning_rate", value=None),
                   "an unknown setting": setter("config", "clairvoyance", value=1),
                   "an unknown teacher": setter("config", "demo_tuning", value="clairvoyant"),
                   "a grip expectile of 1": setter("config", "demo_grip_expectile", value=1.0),
                   "a negative command noise": setter("config", "demo_command_noise", value=[0.0, -0.2]),
                   "an unknown evaluation part": setter("config", "eval_parts", value=["9"]),
                   "an unknown training backend": setter("config", "train_backends", value=["mujoco", "gazebo"])}.items():
    add("train", "--resume", "pol", policy=POSITION, edit=edit, files=CHECKPOINTED, id=f"train --resume run.json {name}")

# --- policy files -------------------------------------------------------------------------------------------
ZIP = (EXAMPLES / POSITION / "policy.zip").read_bytes()


def zipped(compression: int = zipfile.ZIP_STORED, **members: bytes) -> bytes:
    """A zip holding ``members``."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression) as archive:
        for name, content in members.items():
            archive.writestr(name, content)
    return buffer.getvalue()


POLICY_FILES: dict[str, dict[str, str | bytes | None]] = {
    "not a zip": {"pol/policy.zip": b"not a zip"}, "truncated": {"pol/policy.zip": ZIP[: len(ZIP) // 2]},
    "empty": {"pol/policy.zip": b""}, "a zip without members": {"pol/policy.zip": zipped()},
    "a zip with garbage data": {"pol/policy.zip": zipped(data=b"\xff{", **{"policy.pth": b"x"})},
    "a zip with garbage weights": {"pol/policy.zip": zipped(data=b"{}", **{"policy.pth": b"not torch"})},
    "a folder for the zip": {"pol/policy.zip": None},
    "a zip of 1 000 members": {"pol/policy.zip": zipped(**{f"member{i}": b"" for i in range(1000)})},
}
for name, files in POLICY_FILES.items():
    for command in (("eval", "pol"), ("deploy", "pol"), ("rollout", "pol", "--controller", "policy"),
                    ("export", "pol", "--out", "exported")):
        policy = DEPLOY if command[0] == "deploy" else POSITION
        add(*command, policy=policy, files=files, id=f"{command[0]} policy {name}")
add("eval", "norun", files={"norun": None}, id="eval a folder without a policy")
add("eval", "pol/policy.zip", files={"pol/policy.zip": ZIP}, id="eval a zip without its run file")
add("deploy", "norun", files={"norun/run.json": "{}"}, id="deploy a folder with only a run file")
for name, member in (("model garbage", "policy.onnx"), ("contract garbage", "policy.json")):
    for command in (("eval", "pol"), ("deploy", "pol"), ("rollout", "pol", "--controller", "policy")):
        add(*command, policy=f"{DEPLOY}/export", files={f"pol/{member}": b"\x00garbage"},
            id=f"{command[0]} exported {name}")

# --- files that are not regular, or past their caps, and crafted ONNX models (issue 25) ----------------------
SPECIAL = {"a FIFO": Fifo(), "a symlink to /dev/zero": Link("/dev/zero")}
"""Files that a plain read waits on forever, or reads without end."""
for name, special in SPECIAL.items():
    for member in ("policy.onnx", "policy.json"):
        for command in (("eval", "pol"), ("deploy", "pol"), ("rollout", "pol", "--controller", "policy")):
            add(*command, policy=f"{DEPLOY}/export", files={f"pol/{member}": special},
                id=f"{command[0]} exported {member} {name}")
    for command in (("eval", "pol"), ("export", "pol", "--out", "exported"), ("train", "--resume", "pol")):
        add(*command, policy=POSITION, files={"pol/run.json": special}, id=f"{command[0]} run.json {name}")
    add("eval", "pol", policy=POSITION, files={"pol/policy.zip": special}, id=f"eval policy.zip {name}")
    add("train", "--resume", "pol", policy=POSITION, files={**CHECKPOINTED, "pol/episodes.csv": special},
        id=f"train --resume episodes.csv {name}")
    for log in ("evaluations.csv", "eval_summary.json"):
        add("export", "pol", "--out", "exported", policy=POSITION, files={f"pol/{log}": special},
            id=f"export {log} {name}")
RUN_FILE_PAST_ITS_CAP = '{"format": "pivotctl-run/1"' + " " * 2**21 + "}"
"""A run file of 2 MiB (its cap is 1 MiB): whitespace, so that only the cap refuses it."""
for command in (("eval", "pol"), ("deploy", "pol"), ("export", "pol", "--out", "exported"), ("train", "--resume", "pol")):
    add(*command, policy=POSITION, files={"pol/run.json": RUN_FILE_PAST_ITS_CAP}, id=f"{command[0]} run.json of 2 MiB")
LISTS = zipped(compression=zipfile.ZIP_DEFLATED, data=b"[" + b"[]," * (2**26 // 3) + b"[]]", **{"policy.pth": b"x"})
"""A policy zip of some 200 kB whose data member unpacks to 64 MiB of empty lists (1.7 GB once parsed)."""
for command in (("eval", "pol"), ("export", "pol", "--out", "exported")):
    add(*command, policy=POSITION, files={"pol/policy.zip": LISTS}, id=f"{command[0]} policy data of 64 MiB of lists")
add("train", "--resume", "pol", policy=POSITION, files={"pol/checkpoints/pivot_1024_steps.zip": LISTS},
    id="train --resume a checkpoint whose data is 64 MiB of lists")
for name, special in SPECIAL.items():
    add("train", "--resume", "pol", policy=POSITION,
        files={**CHECKPOINTED, "pol/checkpoints/pivot_vecnormalize_1024_steps.json": special},
        id=f"train --resume a checkpoint's statistics {name}")
HUGE_FIELD = "1" * 200_000
for name, text in (("a NUL byte", "step,success_rate\n0,\x001\n"),
                   ("a 200 kB field", f"step,success_rate\n0,{HUGE_FIELD}\n"),
                   ("a step that is not a number", "step,success_rate\nlots,1.0\n"),
                   ("a ragged row", "step,success_rate\n0\n"),
                   ("a rate that is not a number", "step,success_rate\n0,high\n"), ("binary", b"\xff\xfe\x00")):
    add("export", "pol", "--out", "exported", policy=POSITION, files={"pol/evaluations.csv": text},
        id=f"export evaluations.csv {name}")
    add("train", "--resume", "pol", policy=POSITION, files={**CHECKPOINTED, "pol/evaluations.csv": text},
        id=f"train --resume evaluations.csv {name}")
add("train", "--resume", "pol", policy=POSITION,
    files={**CHECKPOINTED, "pol/evaluations.csv": "step,success_rate,mean_abs_error\n0,,1.0\n"},
    id="train --resume evaluations.csv an evaluation without its success rate")
for name, text in (("a step that is not a number", "step,return\n1.5e3,2\n"), ("a negative step", "step,return\n-1,2\n"),
                   ("a 5000-digit step", f"step,return\n{BIG},2\n"), ("a 200 kB field", f"step,return\n1,{HUGE_FIELD}\n")):
    add("train", "--resume", "pol", policy=POSITION, files={**CHECKPOINTED, "pol/episodes.csv": text},
        id=f"train --resume episodes.csv {name}")
for name, text in (("deep", DEEP), ("a list", "[]"), ("nested entries", json.dumps({"overall": {"a": {"b": 1}}})),
                   ("a huge int", BIG), ("not JSON", "{")):
    add("export", "pol", "--out", "exported", policy=POSITION, files={"pol/eval_summary.json": text},
        id=f"export eval_summary.json {name}")


def exported(graph: object, external: bool = False) -> dict[str, Content]:
    """An exported folder's ``policy.onnx`` of ``graph`` (an ONNX GraphProto) and a ``policy.json``
    whose digest matches it.

    With ``external``, the initializers are saved as external data, to ``weights.bin`` both in the
    folder and in the working folder (where onnxruntime looks for it when given the model as bytes).
    """
    import tempfile

    import onnx
    from onnx import helper

    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    files: dict[str, Content] = {}
    if external:
        with tempfile.TemporaryDirectory() as folder:
            onnx.save_model(model, f"{folder}/policy.onnx", save_as_external_data=True, location="weights.bin",
                            size_threshold=0)
            data = Path(folder, "policy.onnx").read_bytes()
            files = {name: Path(folder, "weights.bin").read_bytes() for name in ("pol/weights.bin", "weights.bin")}
    else:
        data = model.SerializeToString()
    record = json.loads((EXAMPLES / DEPLOY / "export" / "policy.json").read_text())
    record["onnx"]["sha256"] = hashlib.sha256(data).hexdigest()
    return files | {"pol/policy.onnx": data, "pol/policy.json": json.dumps(record)}


def crafted_models() -> dict[str, dict[str, Content]]:
    """Crafted exported policies (observations as wide as the deploy example's), each with its digest."""
    import numpy as np
    from onnx import TensorProto, helper, numpy_helper

    width = json.loads((EXAMPLES / DEPLOY / "export" / "policy.json").read_text())["contract"]["observation_size"]

    def signature(name: str, kind: int, width: int) -> object:
        return helper.make_tensor_value_info(name, kind, ["N", width])

    def constant(name: str, value: object, kind: object = np.float32) -> object:
        return numpy_helper.from_array(np.array(value, kind), name)

    def graph(nodes: list, initializers: list, inputs: object = None, outputs: object = None) -> object:
        return helper.make_graph(nodes, "policy", [inputs or signature("observation", TensorProto.FLOAT, width)],
                                 [outputs or signature("action", TensorProto.FLOAT, 2)], initializer=initializers)

    weights = constant("weights", np.zeros((width, 2)))
    act = helper.make_node("MatMul", ["observation", "weights"], ["a"])
    ones = helper.make_tensor("one", TensorProto.FLOAT, [1], [1.0])
    scaled = [helper.make_node("ConstantOfShape", ["shape"], ["ones"], value=ones),
              helper.make_node("ReduceSum", ["ones"], ["sum"], keepdims=0), act,
              helper.make_node("Mul", ["a", "sum"], ["action"])]
    """The action times the sum of a tensor of ones of the shape ``shape``."""
    sized = [helper.make_node("Abs", ["observation"], ["abs"]), helper.make_node("ReduceMax", ["abs"], ["m"], keepdims=0),
             helper.make_node("Add", ["m", "1"], ["m1"]), helper.make_node("Mul", ["m1", "4e9"], ["n"]),
             helper.make_node("Cast", ["n"], ["count"], to=TensorProto.INT64),
             helper.make_node("Unsqueeze", ["count", "axis"], ["shape"])]
    """``shape``: at least 4e9, from the observation, so that only a run knows it."""
    many = graph([], [])
    many.node.extend([helper.make_node("Relu", ["observation"], ["observation"])] * 600_000)
    return {
        "with external data": exported(graph([helper.make_node("MatMul", ["observation", "weights"], ["action"])],
                                             [weights]), external=True),
        "of 600 000 nodes": exported(many),
        "declaring a 4G-element tensor": exported(graph(scaled, [weights, constant("shape", [2**16, 2**16], np.int64)])),
        "asking for 16 GB as it runs": exported(graph(sized + scaled, [weights, constant("1", 1.0), constant("4e9", 4e9),
                                                                        constant("axis", [0], np.int64)])),
        "with a double input": exported(graph([helper.make_node("Cast", ["observation"], ["x"], to=TensorProto.FLOAT),
                                               helper.make_node("MatMul", ["x", "weights"], ["action"])], [weights],
                                              inputs=signature("observation", TensorProto.DOUBLE, width))),
        "with a string output": exported(graph([act, helper.make_node("Cast", ["a"], ["action"], to=TensorProto.STRING)],
                                               [weights], outputs=signature("action", TensorProto.STRING, 2))),
    }


for name, files in crafted_models().items():
    commands = [("eval", "pol", "--targets", "0", "--runs", "1"), ("rollout", "pol", "--controller", "policy")]
    if name != "asking for 16 GB as it runs":  # a policy that fails as it acts is a fault of deploy's (exit 1)
        commands.append(("deploy", "pol"))
    for command in commands:
        add(*command, policy=f"{DEPLOY}/export", files=files, id=f"{command[0]} a model {name}")

# The executors, seeds and the tune file (issue 15), and a results folder eval would overwrite.
TUNE = 'preset = "smoke"\nsteps = 1024\n[search]\nseed = [0, 1]\n'
for name, text in (("malformed TOML", "preset = \n"), ("unknown key", TUNE + "nonsense = 1\n"),
                   ("unknown preset", TUNE.replace('"smoke"', '"turbo"')),
                   ("a value of the wrong type", TUNE + 'learning_rate = "fast"\n'),
                   ("an empty search", 'preset = "smoke"\nsteps = 1024\n[search]\nseed = []\n'),
                   ("a seed repeated", TUNE.replace("[0, 1]", "[1, 1]")),
                   ("a field that does not exist", TUNE + "warp_drive = [1, 2]\n"),
                   ("demonstrations with torque",
                    TUNE.replace("[search]", '[env]\nactuator = "torque"\n[train]\ndemos = 20\n[search]')),
                   ("steps beyond the cap", TUNE.replace("1024", "1_000_000_000")),
                   ("an unknown teacher", TUNE + 'demo_tuning = ["clairvoyant"]\n'),
                   ("a grip expectile of 1", TUNE + "demo_grip_expectile = [0.5, 1.0]\n"),
                   ("a negative command noise",
                    TUNE.replace("[search]", "[train]\ndemo_command_noise = [0.0, -0.2]\n[search]")),
                   ("binary", "\x00\xff")):
    add("tune", "tune.toml", "--out", "exp", files={"tune.toml": text}, id=f"tune file: {name}")
add("tune", "missing.toml", id="tune file missing")
add("tune", "tune.toml", "--out", "exp", "--resume", files={"tune.toml": TUNE}, id="tune --resume without an experiment")
add("tune", "tune.toml", "--address", " ", files={"tune.toml": TUNE}, id="tune with an empty address")
for seeds in ("0,x", "1,1", ",", "-1", "0," * 101 + "0"):
    add("train", "--preset", "smoke", "--seeds", seeds, id=f"train --seeds {seeds[:12]}")
add("train", "--executor", "ray", id="train --executor without --seeds")
add("train", "--seeds", "0,1", "--executor", "slurm", id="train an unknown executor")
add("train", "--seeds", "0,1", "--seed", "3", id="train --seeds with --seed")
add(*SCRIPTED, "--executor", "slurm", id="eval an unknown executor")
add(*SCRIPTED, "--executor", "ray", "--workers", "2", id="eval --workers with ray")
add(*SCRIPTED, "--address", "127.0.0.1:1", id="eval --address without ray")
add(*SCRIPTED, "--targets", "0", "--runs", "1", "--out", "ev", files={"ev/results.json": "{}"},
    id="eval --out that holds results")
add("plot", "ev", "ev", files={"ev/results.json": results()}, id="plot of several sources without --out")


@pytest.mark.parametrize("case", CASES)
def test_hostile_input_is_refused_in_one_line_and_leaves_nothing_behind(case: Case, tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    case.prepare(tmp_path)
    before = snapshot(tmp_path)
    outcome = run(case.args)
    lines = outcome.stderr.strip().splitlines()
    assert outcome.code == 2, f"exit {outcome.code}; stderr {outcome.stderr[-2000:]!r}"
    assert len(lines) == 1 and lines[0].startswith("pivotctl: error: "), outcome.stderr[-2000:]
    assert "Traceback" not in outcome.stdout + outcome.stderr
    assert outcome.seconds < SECONDS
    assert snapshot(tmp_path) == before


def test_the_corpus_is_large_and_covers_every_command() -> None:
    commands = {case.values[0].args[0] for case in CASES}
    assert len(CASES) >= 120
    assert {"info", "rollout", "train", "tune", "plot", "parity", "eval", "deploy", "export", "emulate"} <= commands


def test_json_output_turns_non_finite_numbers_into_null() -> None:
    report = {"final_error": math.nan, "cells": [{"mean": math.inf}, (1.0, -math.inf)], "name": "x", "n": 3}
    text = jsonout.dumps(report)
    assert json.loads(text, parse_constant=lambda name: pytest.fail(f"{name} in JSON output")) == {
        "final_error": None, "cells": [{"mean": None}, [1.0, None]], "name": "x", "n": 3}


def test_a_rollout_that_ends_in_nan_still_prints_valid_json(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The command's own ``--json`` path goes through the strict encoder (a blown-up simulation gives NaN)."""
    import pivotctl.rollout
    from pivotctl.rollout import RolloutResult

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(pivotctl.rollout, "rollout", lambda *args, **kwargs: RolloutResult(
        target=30.0, final_error=math.nan, steps=4000, success=False, dropped=True, episode_return=-math.inf,
        time_to_success=None))
    outcome = run(("rollout", "--json"))
    assert outcome.code == 0, outcome.stderr
    report = json.loads(outcome.stdout, parse_constant=lambda name: pytest.fail(f"{name} in JSON output"))
    assert report["final_error"] is None and report["episode_return"] is None


def test_an_eval_with_nan_errors_writes_valid_json(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import pivotctl.sweep
    from pivotctl.sweep import CellResult

    monkeypatch.chdir(tmp_path)
    nan_cell = CellResult(backend="mujoco", part="1", target=0.0, runs=1, success_rate=0.0, drop_rate=1.0,
                          error_mean=math.nan, error_std=math.nan, abs_error_mean=math.nan, steps_to_success=None)
    monkeypatch.setattr(pivotctl.sweep, "sweep", lambda todo, workers=1, on_result=None: [nan_cell for _ in todo])
    outcome = run((*SCRIPTED, "--targets", "0", "--runs", "1", "--out", "ev", "--json"))
    assert outcome.code == 0, outcome.stderr
    strict = {"parse_constant": lambda name: pytest.fail(f"{name} in JSON output")}
    for text in (outcome.stdout, (tmp_path / "ev" / "results.json").read_text()):
        assert json.loads(text, **strict)["cells"][0]["error_mean"] is None
    assert run(("plot", "ev", "--out", "fig.png")).code == 0, "plot reads the nulls back"

