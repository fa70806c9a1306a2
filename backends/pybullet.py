"""PyBullet backend: builds the MuJoCo backend's cell from the same scene, headless.

One multibody is the arm: a fixed base on joint R's axis, the arm box turning on R about y, and two
prismatic fingers with sphere tips. The part is a free box, the floor a plane. Bullet's joint motors
are switched off; the MuJoCo model's actuator laws are computed here every physics step and applied
as joint torques and forces, so both simulators drive the cell with the same servos.

What Bullet models differently, and how this backend matches MuJoCo (``pivotctl parity`` compares them):

- Friction coefficients combine by product in Bullet, by maximum in MuJoCo (see ``_build``).
- Bullet has no joint armature: the finger links carry it as mass (see ``_build``).
- Contact softness: MuJoCo gives a contact a time constant, so its stiffness in N/m grows with the
  effective mass of the bodies in contact (a light part is gripped more softly, hence with less force
  at the same finger setpoint); Bullet takes a stiffness in N/m. Each fingertip contact gets
  ``m_eff * omega^2`` with MuJoCo's natural frequency (:data:`CONTACT_FREQUENCY_STEPS`), which gives
  MuJoCo's fingertip force within 1 % at the loose grip and 5 % at full closure, for every part.
- Creep: Bullet's friction anchors (``frictionAnchor``) keep a sticking contact from drifting under a
  sustained load, the role of MuJoCo's noslip solver.
- Joint limits: Bullet's act only once violated, so joint R's is set inside the stop (``LIMIT_MARGIN``).
"""

from __future__ import annotations

import math
import weakref

from pivotctl.backends import quiet_import
from pivotctl.backends.base import Actuator, Backend, State
from pivotctl.backends.geometry import (
    FLOOR_FRICTION,
    FLOOR_HEIGHT,
    LIMIT_MARGIN,
    box_inertia,
    finger_moments,
    finger_rest_offset,
    gripped_pose,
)
from pivotctl.scene import Scene

pybullet = quiet_import("pybullet")  # it prints a build-time banner from C as it loads

ARM, UPPER, LOWER = 0, 1, 2
"""Joint (and link) indices in the arm multibody: R, then the two finger slides."""
JOINTS = (ARM, UPPER, LOWER)
PARKED = (0.0, 0.0, 10.0)
"""Where the part waits at reset, out of reach of every other body, while its old contacts are dropped."""
CONTACT_FREQUENCY_STEPS = 1.62
"""*Calibrated*: natural frequency of a fingertip contact times the physics step (810 rad/s at 2 ms).
MuJoCo's contacts (solref time constant of 2 steps, impedance 0.9) have about 1.58 / physics_dt; 1.62
matches MuJoCo's fingertip force at the loose grip 0.225 within 1 % for each part (7.16, 6.50, 7.39 N
against 7.16, 6.45, 7.41 N). It scales with the physics step, as MuJoCo's does."""


class PybulletBackend(Backend):
    """The pivoting cell in PyBullet, each instance in its own physics client."""

    name = "pybullet"

    def __init__(self, scene: Scene, part: str = "1", actuator: Actuator = "position") -> None:
        super().__init__(scene, part, actuator)
        self._client = pybullet.connect(pybullet.DIRECT)
        self._disconnect = weakref.finalize(self, pybullet.disconnect, physicsClientId=self._client)
        self._build()
        arm, grip, sim = scene.arm, scene.gripper, scene.sim
        self._n_settle = round(sim.settle_time / sim.physics_dt)
        self._dt = sim.physics_dt
        self._limit = math.radians(arm.joint_limit_deg)
        self._travel = grip.travel
        self._opening0 = 2 * (finger_rest_offset(scene, self.part) - grip.tip_radius)
        self._drop2 = scene.task.drop_distance ** 2
        self._grasp_offset = self.part.grasp_offset
        self._tool = arm.tool_length
        # The servo laws as coefficients: arm torque = drive - stiffness * q - damping * qdot, where the position
        # actuator's drive is kp * setpoint and the torque actuator's is gear * command (no stiffness).
        self._arm_stiffness = arm.kp if actuator == "position" else 0.0
        self._arm_damping = arm.damping
        self._finger_kp, self._finger_damping = grip.kp, grip.damping
        self._arm_drive = self._finger_setpoint = 0.0
        self._steps = 0

    def _build(self) -> None:
        """Create the bodies with their masses, friction and contact settings, all from the scene."""
        scene, part, c = self.scene, self.part, self._client
        arm, grip, con, sim = scene.arm, scene.gripper, scene.contact, scene.sim
        pybullet.setPhysicsEngineParameter(fixedTimeStep=sim.physics_dt, numSubSteps=0, deterministicOverlappingPairs=1,
                                           physicsClientId=c)
        pybullet.setGravity(0.0, 0.0, sim.gravity, physicsClientId=c)
        plane = pybullet.createCollisionShape(pybullet.GEOM_PLANE, physicsClientId=c)
        floor = pybullet.createMultiBody(0.0, plane, basePosition=(0.0, 0.0, FLOOR_HEIGHT), physicsClientId=c)

        # Bullet has no armature: each finger link carries finger mass + armature, which is what its slide feels
        # in MuJoCo, with the centre of mass and inertia placed so that joint R feels only the finger's own mass
        # (the same gravity torque and moment of inertia about R as in MuJoCo).
        finger_mass = grip.finger_mass + grip.armature
        first, second = finger_moments(scene)
        com_z = first / finger_mass
        finger_inertia = second - finger_mass * com_z**2
        half_box = tuple(s / 2 for s in arm.box_size)
        tip = pybullet.createCollisionShape(pybullet.GEOM_SPHERE, radius=grip.tip_radius, physicsClientId=c)
        y0, tip_z = finger_rest_offset(scene, part), -arm.tool_length
        self._arm = pybullet.createMultiBody(
            baseMass=0.0,
            linkMasses=[arm.mass, finger_mass, finger_mass],
            linkCollisionShapeIndices=[-1, tip, tip],
            linkVisualShapeIndices=[-1, -1, -1],
            linkPositions=[(0.0, 0.0, 0.0), (0.0, y0, tip_z), (0.0, -y0, tip_z)],
            linkOrientations=[(0.0, 0.0, 0.0, 1.0)] * 3,
            linkInertialFramePositions=[(0.0, 0.0, -half_box[2]), (0.0, 0.0, com_z - tip_z), (0.0, 0.0, com_z - tip_z)],
            linkInertialFrameOrientations=[(0.0, 0.0, 0.0, 1.0)] * 3,
            linkParentIndices=[0, ARM + 1, ARM + 1],
            linkJointTypes=[pybullet.JOINT_REVOLUTE, pybullet.JOINT_PRISMATIC, pybullet.JOINT_PRISMATIC],
            linkJointAxis=[(0.0, 1.0, 0.0), (0.0, -1.0, 0.0), (0.0, 1.0, 0.0)],
            physicsClientId=c,
        )
        # Bullet's joint limit acts only once violated, so it is set LIMIT_MARGIN inside the stop, like MuJoCo's.
        limit = math.radians(arm.joint_limit_deg) - LIMIT_MARGIN
        pybullet.changeDynamics(self._arm, ARM, localInertiaDiagonal=box_inertia(arm.mass, half_box),
                                jointLowerLimit=-limit, jointUpperLimit=limit, physicsClientId=c)
        # Bullet multiplies two bodies' sliding coefficients and combines spinning (and rolling) friction as
        # spinning_a * sliding_b + spinning_b * sliding_a. With the part at sliding 1 and no spinning friction, a
        # fingertip contact gets exactly the fingertip's coefficients, the scene's, as MuJoCo's maximum rule does.
        # The contact spring: MuJoCo's natural frequency on the effective mass of fingertip and part. No added damping:
        # Bullet's implicit soft contact already damps with stiffness * physics_dt (0.8 of critical here), and any more
        # makes a released grip lose its force faster than MuJoCo's does.
        m_eff = 1 / (1 / finger_mass + 1 / part.mass)
        stiffness = m_eff * (CONTACT_FREQUENCY_STEPS / sim.physics_dt) ** 2
        for finger in (UPPER, LOWER):
            pybullet.changeDynamics(self._arm, finger, localInertiaDiagonal=(finger_inertia,) * 3, jointLowerLimit=0.0,
                                    jointUpperLimit=grip.travel, lateralFriction=con.sliding,
                                    spinningFriction=con.torsional, rollingFriction=con.rolling, frictionAnchor=1,
                                    contactStiffness=stiffness, contactDamping=0.0, physicsClientId=c)
        half = (part.width / 2, part.thickness / 2, part.length / 2)
        box = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half, physicsClientId=c)
        self._part = pybullet.createMultiBody(part.mass, box, physicsClientId=c)
        pybullet.changeDynamics(self._part, -1, localInertiaDiagonal=box_inertia(part.mass, half), lateralFriction=1.0,
                                spinningFriction=0.0, rollingFriction=0.0, frictionAnchor=1, physicsClientId=c)
        sliding, torsional, rolling = FLOOR_FRICTION
        pybullet.changeDynamics(floor, -1, lateralFriction=sliding, spinningFriction=torsional, rollingFriction=rolling,
                                physicsClientId=c)
        # Bullet damps multibodies and lets them sleep by default; MuJoCo does neither.
        for body, links in ((self._arm, (-1, *JOINTS)), (self._part, (-1,))):
            for link in links:
                pybullet.changeDynamics(body, link, linearDamping=0.0, angularDamping=0.0,
                                        activationState=pybullet.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=c)
        pybullet.setJointMotorControlArray(self._arm, JOINTS, pybullet.VELOCITY_CONTROL, forces=(0.0,) * 3,
                                           physicsClientId=c)

    def _physics_step(self) -> None:
        """Apply the servo laws to the current joint state and advance one physics step."""
        c, kp, damping, setpoint = self._client, self._finger_kp, self._finger_damping, self._finger_setpoint
        (q, v, _, _), (qa, va, _, _), (qb, vb, _, _) = pybullet.getJointStates(self._arm, JOINTS, physicsClientId=c)
        forces = (self._arm_drive - self._arm_stiffness * q - self._arm_damping * v,
                  kp * (setpoint - qa) - damping * va, kp * (setpoint - qb) - damping * vb)
        pybullet.setJointMotorControlArray(self._arm, JOINTS, pybullet.TORQUE_CONTROL, forces=forces, physicsClientId=c)
        pybullet.stepSimulation(physicsClientId=c)

    def _place(self, arm: float, pose: tuple[tuple[float, ...], tuple[float, ...]]) -> None:
        """Put joint R at ``arm`` (rad) and the part at ``pose``, both at rest."""
        c = self._client
        pybullet.resetJointState(self._arm, ARM, arm, 0.0, physicsClientId=c)
        pybullet.resetBasePositionAndOrientation(self._part, *pose, physicsClientId=c)
        pybullet.resetBaseVelocity(self._part, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), physicsClientId=c)

    def reset(self, arm_angle: float = 0.0, part_angle: float = 0.0, grip: float = 1.0) -> State:
        c = self._client
        # Forget the last episode's contacts (their warm-start impulses and friction anchors), so that a reset does
        # not depend on what ran before: out of reach of everything, collision detection drops the part's contacts.
        pybullet.resetBasePositionAndOrientation(self._part, PARKED, (0.0, 0.0, 0.0, 1.0), physicsClientId=c)
        pybullet.performCollisionDetection(physicsClientId=c)
        q = math.radians(arm_angle)
        centre, phi = gripped_pose(self.scene, self.part, arm_angle, part_angle)
        pose = (tuple(centre), (0.0, math.sin(phi / 2), 0.0, math.cos(phi / 2)))
        self._place(q, pose)
        # Fingers start at the part's faces, so the grip builds from the first step.
        for finger in (UPPER, LOWER):
            pybullet.resetJointState(self._arm, finger, self.scene.gripper.clearance, 0.0, physicsClientId=c)
        self.command(arm_angle if self.actuator == "position" else 0.0, grip)
        # Close the fingers on the part with arm and part held in place, then let go and start the clock.
        for _ in range(self._n_settle):
            self._physics_step()
            self._place(q, pose)
        self._steps = 0
        return self.state()

    def _apply(self, arm: float, grip: float) -> None:
        if self.actuator == "position":
            self._arm_drive = self._arm_stiffness * min(max(math.radians(arm), -self._limit), self._limit)
        else:
            self._arm_drive = self.scene.arm.torque_gear * min(max(arm, -1.0), 1.0)
        self._finger_setpoint = min(max(grip, 0.0), 1.0) * self._travel

    def advance(self, physics_steps: int) -> None:
        for _ in range(physics_steps):
            self._physics_step()
        self._steps += physics_steps

    def state(self) -> State:
        c = self._client
        (q, v, _, _), (qa, _, _, _), (qb, _, _, _) = pybullet.getJointStates(self._arm, JOINTS, physicsClientId=c)
        (px, _, pz), (x, y, z, w) = pybullet.getBasePositionAndOrientation(self._part, physicsClientId=c)
        _, (wx, wy, wz) = pybullet.getBaseVelocity(self._part, physicsClientId=c)
        # Entries of the part's rotation matrix: its angle about y (R02, R00), where its grasp point lies (R02, R22)
        # and its local y axis (column 1), about which MuJoCo reports a free body's angular velocity.
        r00, r02, r22 = 1 - 2 * (y * y + z * z), 2 * (x * z + w * y), 1 - 2 * (x * x + y * y)
        r01, r11, r21 = 2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)
        rel = (math.atan2(r02, r00) - q + math.pi) % (2 * math.pi) - math.pi
        # Grasp point on the part minus the fingertips' midpoint, in the x-z plane.
        dx = px + r02 * self._grasp_offset + self._tool * math.sin(q)
        dz = pz + r22 * self._grasp_offset + self._tool * math.cos(q)
        return State(
            time=self._steps * self._dt,
            arm_angle=math.degrees(q),
            arm_velocity=math.degrees(v),
            finger_opening=self._opening0 - qa - qb,
            part_angle=math.degrees(rel),
            part_velocity=math.degrees(r01 * wx + r11 * wy + r21 * wz - v),
            held=dx * dx + dz * dz < self._drop2,
        )

    def part_pose(self) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        position, orientation = pybullet.getBasePositionAndOrientation(self._part, physicsClientId=self._client)
        return tuple(position), tuple(orientation)

    def grip_force(self) -> float:
        # Only the fingertips of the arm have collision shapes, so every arm-part contact is a fingertip's.
        contacts = pybullet.getContactPoints(self._arm, self._part, physicsClientId=self._client)
        return sum(contact[9] for contact in contacts) / 2

    def close(self) -> None:
        """Disconnect this instance's physics client (done anyway when the backend is garbage-collected)."""
        self._disconnect()
