"""Rollouts recorded to Rerun ``.rrd`` files: the cell in 3D and the task's numbers, step by step.

Each rollout lies under a prefix of its own (``rollout``, ``deploy``,
``eval/mujoco/part1/target30/run0``, ``train/step100000/part1/target30``), so a sweep's rollouts browse
as a tree::

    PREFIX/cell/arm                    joint R's rotation, with the arm's box
    PREFIX/cell/arm/finger_upper       the finger's stroke, with its fingertip
    PREFIX/cell/arm/finger_lower
    PREFIX/cell/part                   the part's pose, with its box
    PREFIX/angles/theta_part           deg; also theta_tgt, band_low, band_high (the success zone's
                                       edges) and arm (in deploy arm_commanded, arm_smoothed, arm_measured)
    PREFIX/error                       theta_part - theta_tgt, deg
    PREFIX/finger_opening              d_dist, mm
    PREFIX/reward                      (env rollouts)

on the timelines ``step`` (control steps) and ``sim_time``. A rollout's values are buffered while
it runs and sent as columns when it ends, one message per entity: logging each step as it came
would cost more than stepping the simulator. Files are only written, never streamed to a viewer:
Rerun encodes the recording in memory, and :meth:`Recording.close` writes it beside its place and
renames it there, so a full disk leaves no file (rather than part of one) and a refusal in one line,
and no write waits on Rerun's file writer (whose failure would stall the flush).
"""

from __future__ import annotations

import math
import os
import uuid
from collections import defaultdict
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from pivotctl import rules
from pivotctl.backends.base import State
from pivotctl.backends.geometry import finger_bar
from pivotctl.errors import InputError
from pivotctl.folders import atomic_write, missing_folders, remove_made
from pivotctl.scene import Scene

Pose = tuple[tuple[float, float, float], tuple[float, float, float, float]]
"""A position (m) and a quaternion (x, y, z, w)."""


class RecordingError(InputError):
    """A recording that cannot be written."""


def _rot_y(angle_deg: float) -> tuple[float, float, float, float]:
    half = math.radians(angle_deg) / 2
    return (0.0, math.sin(half), 0.0, math.cos(half))


FLUSH_TIMEOUT_S = 10.0
"""Longest wait for Rerun to encode what was logged, when a recording is closed."""


class Recording:
    """One ``.rrd`` file, opened on a layout that shows the rollout under ``prefix``; written by :meth:`close`."""

    def __init__(self, path: str | Path, prefix: str) -> None:
        if os.environ.get("RERUN", "").lower() in ("0", "off", "false", "no"):
            raise RecordingError(f"RERUN={os.environ['RERUN']} in the environment disables Rerun's recording; unset it")
        self.path = Path(path)
        self.stream = rr.RecordingStream("pivotctl", recording_id=str(uuid.uuid4()))
        self._encoded = self.stream.binary_stream()
        self.stream.send_blueprint(blueprint(prefix), make_active=False, make_default=True)

    def trace(self, prefix: str, scene: Scene, part: str) -> RolloutTrace:
        """A new rollout under ``prefix``."""
        return RolloutTrace(self.stream, prefix, scene, part)

    def close(self) -> None:
        """Write the file (whole or not at all), and its folder if missing; :class:`RecordingError` in one
        line if it cannot be written, and then the folders made for it are gone again."""
        data = self._encoded.read(flush=True, flush_timeout_sec=FLUSH_TIMEOUT_S) or b""
        self.stream.disconnect()
        made = missing_folders(self.path.parent)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(self.path, lambda tmp: tmp.write_bytes(data))
        except OSError as exc:
            remove_made(made)
            raise RecordingError(f"cannot write the recording {self.path}: {exc.strerror or exc}") from None


def blueprint(prefix: str) -> rrb.Blueprint:
    """The cell in 3D beside the angles and the error of the rollout under ``prefix``."""
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial3DView(origin=f"{prefix}/cell", name="cell"),
        rrb.Vertical(rrb.TimeSeriesView(origin=f"{prefix}/angles", name="angles (deg)"),
                     rrb.TimeSeriesView(origin=prefix, contents=[f"{prefix}/error", f"{prefix}/finger_opening"],
                                        name="error (deg) and finger opening (mm)")),
    ), collapse_panels=True)


class RolloutTrace:
    """The per-step record of one rollout, sent to its recording by :meth:`close`."""

    def __init__(self, stream: rr.RecordingStream, prefix: str, scene: Scene, part: str) -> None:
        self.stream, self.prefix = stream, prefix
        self.control_dt = scene.sim.control_dt
        self._tip_radius, self._tip_z = scene.gripper.tip_radius, -scene.arm.tool_length
        self._columns: dict[str, list[float]] = defaultdict(list)
        self._steps: list[int] = []
        self._poses: dict[str, list[Pose]] = defaultdict(list)
        self._static_cell(scene, part)

    def _static_cell(self, scene: Scene, part: str) -> None:
        """The bodies' boxes, in their own frames, once."""
        arm, shape, p = scene.arm, scene.part(part), self.prefix
        (bx, by, bz), radius = (s / 2 for s in arm.box_size), scene.gripper.tip_radius
        log = self.stream.log
        log(f"{p}/cell/arm/box", rr.Boxes3D(half_sizes=[(bx, by, bz)], centers=[(0, 0, -bz)], colors=[(128, 140, 153)]),
            static=True)
        half, (_, bar_y, bar_z) = finger_bar(scene)
        for name, sign in (("finger_upper", 1), ("finger_lower", -1)):
            boxes = rr.Boxes3D(half_sizes=[(radius,) * 3, half], centers=[(0, 0, 0), (0, sign * bar_y, bar_z)],
                               colors=[(204, 77, 51), (77, 77, 89)])
            log(f"{p}/cell/arm/{name}/tip", boxes, static=True)
        log(f"{p}/cell/part/box", rr.Boxes3D(half_sizes=[(shape.width / 2, shape.thickness / 2, shape.length / 2)],
                                             colors=[(51, 128, 204)]), static=True)

    def add(self, step: int, state: State, target: float, part_pose: Pose, reward: float | None = None,
            arm: dict[str, float] | None = None) -> None:
        """The state after control step ``step`` (0: the start), towards ``target``.

        ``arm`` names the arm angles to plot (deg); by default the measured one as ``arm``.
        """
        band = rules.success_band(target)
        values = {"angles/theta_part": state.part_angle, "angles/theta_tgt": target, "angles/band_low": target - band,
                  "angles/band_high": target + band, "error": rules.angle_error(state.part_angle, target),
                  "finger_opening": state.finger_opening * 1e3}
        values |= {f"angles/{name}": angle for name, angle in (arm or {"arm": state.arm_angle}).items()}
        if reward is not None:
            values["reward"] = reward
        for key, value in values.items():
            self._columns[key].append(value)
        self._steps.append(step)
        tip_y = state.finger_opening / 2 + self._tip_radius  # the fingertip's centre off the grasp plane
        self._poses["arm"].append(((0.0, 0.0, 0.0), _rot_y(state.arm_angle)))
        self._poses["arm/finger_upper"].append(((0.0, tip_y, self._tip_z), (0.0, 0.0, 0.0, 1.0)))
        self._poses["arm/finger_lower"].append(((0.0, -tip_y, self._tip_z), (0.0, 0.0, 0.0, 1.0)))
        self._poses["part"].append(part_pose)

    def close(self) -> None:
        """Send the rollout as columns."""
        if not self._steps:
            return
        steps = np.array(self._steps)
        indexes = [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("sim_time", duration=steps * self.control_dt)]
        for key, values in self._columns.items():
            padded = values if len(values) == len(steps) else [math.nan] * (len(steps) - len(values)) + values
            self.stream.send_columns(f"{self.prefix}/{key}", indexes=indexes, columns=rr.Scalars.columns(scalars=padded))
        for body, poses in self._poses.items():
            translations, quaternions = zip(*poses, strict=True)
            self.stream.send_columns(f"{self.prefix}/cell/{body}", indexes=indexes,
                                     columns=rr.Transform3D.columns(translation=translations,
                                                                    quaternion=[rr.Quaternion(xyzw=q) for q in quaternions]))
        self._steps.clear()


def record_env_step(trace: RolloutTrace | None, step: int, env, reward: float | None = None) -> None:
    """Add the state of ``env`` (a :class:`pivotctl.env.PivotEnv`) after control step ``step`` to ``trace``."""
    if trace is not None:
        trace.add(step, env.state, env.target, env.sim.part_pose(), reward=reward)
