"""MuJoCo backend: generates MJCF from the scene and steps it.

Frame: x to the right, z up, y along the finger axis. Joint R turns about y at the origin; the
fingertips sit ``tool_length`` below it and close along y on the part's large faces; the part hangs
from its grasp point. Both fingertips and the part use condim 4, so the torsional coefficient
(about the contact normal, which is the finger axis) governs how easily the part turns.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from pivotctl.backends.base import Actuator, Backend, State
from pivotctl.backends.geometry import (
    FLOOR_FRICTION,
    FLOOR_HEIGHT,
    LIMIT_MARGIN,
    finger_bar,
    finger_rest_offset,
    gripped_pose,
)
from pivotctl.scene import Part, Scene


def _quat_y(angle: float) -> np.ndarray:
    return np.array([math.cos(angle / 2), 0.0, math.sin(angle / 2), 0.0])


def mjcf(scene: Scene, part: Part, actuator: Actuator = "position") -> str:
    """The MJCF model of the cell holding ``part``."""
    arm, grip, con, sim = scene.arm, scene.gripper, scene.contact, scene.sim
    limit = math.radians(arm.joint_limit_deg)
    bx, by, bz = (s / 2 for s in arm.box_size)
    tip_z = -arm.tool_length
    y0 = finger_rest_offset(scene, part)
    friction = f"{con.sliding} {con.torsional} {con.rolling}"
    # Stiff contacts (the smallest time constant MuJoCo allows, two physics steps): with the default
    # 0.02 s the fingertips sink millimetres into the part and the grip loses most of its force.
    solref = f"{2 * sim.physics_dt} 1"
    # A stiff joint-R limit (direct stiffness and damping) that engages LIMIT_MARGIN (1.7 deg) before the stop, so
    # that even full motor torque does not push the joint past +-limit.
    limit_solver = f'solreflimit="-200000 -1000" solimplimit="0.99 0.999 0.001" margin="{LIMIT_MARGIN}"'
    (hx, hy, hz), (_, bar_y, bar_z) = finger_bar(scene)
    fingers = []
    for name, sign in (("B_upper", 1), ("B_lower", -1)):
        fingers.append(f"""
      <body name="{name}" pos="0 {sign * y0} {tip_z}">
        <joint name="{name}_slide" type="slide" axis="0 {-sign} 0" range="0 {grip.travel}" limited="true"
               damping="{grip.damping}" armature="{grip.armature}"/>
        <geom name="{name}_bar" type="box" size="{hx} {hy} {hz}" pos="0 {sign * bar_y} {bar_z}"
              contype="0" conaffinity="0" mass="{grip.finger_mass / 2}" rgba=".3 .3 .35 1"/>
        <geom name="{name}_tip" type="sphere" size="{grip.tip_radius}" condim="4" friction="{friction}" solref="{solref}"
              mass="{grip.finger_mass / 2}" rgba=".8 .3 .2 1"/>
      </body>""")
    if actuator == "position":
        arm_actuator = f'<position name="R" joint="R" kp="{arm.kp}" ctrlrange="{-limit} {limit}"/>'
    else:
        arm_actuator = f'<motor name="R" joint="R" gear="{arm.torque_gear}" ctrlrange="-1 1"/>'
    return f"""
<mujoco model="pivot_cell">
  <option timestep="{sim.physics_dt}" gravity="0 0 {sim.gravity}" noslip_iterations="{sim.noslip_iterations}"
          cone="elliptic" integrator="implicitfast"/>
  <compiler angle="radian" autolimits="true"/>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.01" pos="0 0 {FLOOR_HEIGHT}" friction="{' '.join(map(str, FLOOR_FRICTION))}"
          rgba=".8 .8 .8 1"/>
    <body name="B_main">
      <joint name="R" type="hinge" axis="0 1 0" range="{-limit} {limit}" limited="true" damping="{arm.damping}"
             {limit_solver}/>
      <geom name="B_main" type="box" size="{bx} {by} {bz}" pos="0 0 {-bz}" contype="0" conaffinity="0"
            mass="{arm.mass}" rgba=".5 .55 .6 1"/>
      <site name="grasp" pos="0 0 {tip_z}" size="0.002"/>{"".join(fingers)}
    </body>
    <body name="part">
      <freejoint name="part"/>
      <geom name="part" type="box" size="{part.width / 2} {part.thickness / 2} {part.length / 2}" condim="4"
            friction="{friction}" solref="{solref}" mass="{part.mass}" rgba=".2 .5 .8 1"/>
      <site name="part_grasp" pos="0 0 {part.grasp_offset}" size="0.002"/>
    </body>
  </worldbody>
  <contact>
    <exclude body1="B_upper" body2="B_lower"/>
  </contact>
  <actuator>
    {arm_actuator}
    <position name="B_upper" joint="B_upper_slide" kp="{grip.kp}" ctrlrange="0 {grip.travel}"/>
    <position name="B_lower" joint="B_lower_slide" kp="{grip.kp}" ctrlrange="0 {grip.travel}"/>
  </actuator>
</mujoco>
"""


class MujocoBackend(Backend):
    """The pivoting cell in MuJoCo, with named readings instead of raw qpos indices."""

    name = "mujoco"

    def __init__(self, scene: Scene, part: str = "1", actuator: Actuator = "position") -> None:
        super().__init__(scene, part, actuator)
        self.model = mujoco.MjModel.from_xml_string(mjcf(scene, self.part, actuator))
        self.data = mujoco.MjData(self.model)
        m = self.model
        joint = lambda name: m.joint(name)  # noqa: E731
        self._q_arm = joint("R").qposadr[0]
        self._v_arm = joint("R").dofadr[0]
        self._q_fingers = [joint("B_upper_slide").qposadr[0], joint("B_lower_slide").qposadr[0]]
        self._q_part = joint("part").qposadr[0]
        self._v_part = joint("part").dofadr[0]
        self._v_part_y = self._v_part + 4  # angular velocity about y, in the part's frame
        self._tip_geoms = {m.geom("B_upper_tip").id, m.geom("B_lower_tip").id}
        self._part_geom = m.geom("part").id
        self._opening0 = 2 * (finger_rest_offset(scene, self.part) - scene.gripper.tip_radius)
        self._travel = scene.gripper.travel
        self._limit = math.radians(scene.arm.joint_limit_deg)
        self._drop = scene.task.drop_distance
        self._tool, self._grasp_offset = scene.arm.tool_length, self.part.grasp_offset
        self._n_settle = round(scene.sim.settle_time / scene.sim.physics_dt)

    def reset(self, arm_angle: float = 0.0, part_angle: float = 0.0, grip: float = 1.0) -> State:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        q = math.radians(arm_angle)
        centre, phi = gripped_pose(self.scene, self.part, arm_angle, part_angle)
        d.qpos[self._q_arm] = q
        # Fingers start at the part's faces, so the grip builds from the first step.
        d.qpos[self._q_fingers] = self.scene.gripper.clearance
        d.qpos[self._q_part:self._q_part + 3] = centre
        d.qpos[self._q_part + 3:self._q_part + 7] = _quat_y(phi)
        self.command(arm_angle if self.actuator == "position" else 0.0, grip)
        # Close the fingers on the part with arm and part held in place, then let go and start the clock.
        pose = d.qpos[self._q_part:self._q_part + 7].copy()
        for _ in range(self._n_settle):
            mujoco.mj_step(m, d)
            d.qpos[self._q_arm], d.qvel[self._v_arm] = q, 0.0
            d.qpos[self._q_part:self._q_part + 7], d.qvel[self._v_part:self._v_part + 6] = pose, 0.0
        mujoco.mj_forward(m, d)
        d.time = 0.0
        return self.state()

    def _apply(self, arm: float, grip: float) -> None:
        ctrl = self.data.ctrl
        if self.actuator == "position":
            ctrl[0] = min(max(math.radians(arm), -self._limit), self._limit)
        else:
            ctrl[0] = min(max(arm, -1.0), 1.0)
        ctrl[1] = ctrl[2] = min(max(grip, 0.0), 1.0) * self._travel

    def advance(self, physics_steps: int) -> None:
        mujoco.mj_step(self.model, self.data, nstep=physics_steps)

    def state(self) -> State:
        # From qpos, which mj_step leaves at the end of the step (xpos and xmat still describe its start).
        d = self.data
        qpos, qvel = d.qpos, d.qvel
        q = float(qpos[self._q_arm])
        i = self._q_part
        px, _, pz, w, x, y, z = qpos[i:i + 7].tolist()
        r02, r22 = 2 * (x * z + w * y), 1 - 2 * (x * x + y * y)
        phi = math.atan2(r02, 1 - 2 * (y * y + z * z))
        rel = (phi - q + math.pi) % (2 * math.pi) - math.pi
        # The part's grasp point against the fingertips' centre, in the x-z plane.
        dx = px + self._grasp_offset * r02 + self._tool * math.sin(q)
        dz = pz + self._grasp_offset * r22 + self._tool * math.cos(q)
        upper, lower = self._q_fingers
        return State(
            time=float(d.time),
            arm_angle=math.degrees(q),
            arm_velocity=math.degrees(qvel[self._v_arm]),
            finger_opening=self._opening0 - float(qpos[upper]) - float(qpos[lower]),
            part_angle=math.degrees(rel),
            part_velocity=math.degrees(qvel[self._v_part_y] - qvel[self._v_arm]),
            held=dx * dx + dz * dz < self._drop * self._drop,
        )

    def part_pose(self) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        i = self._q_part
        x, y, z, qw, qx, qy, qz = self.data.qpos[i:i + 7].tolist()
        return (x, y, z), (qx, qy, qz, qw)

    def grip_force(self) -> float:
        d, force, total = self.data, np.zeros(6), 0.0
        for i in range(d.ncon):
            c = d.contact[i]
            if {c.geom1, c.geom2} & self._tip_geoms and self._part_geom in (c.geom1, c.geom2):
                mujoco.mj_contactForce(self.model, d, i, force)
                total += force[0]
        return total / 2

    def close(self) -> None:
        """Nothing to release: MuJoCo's model and data are freed with this object."""
