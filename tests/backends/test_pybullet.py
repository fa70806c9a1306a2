"""Physics of the PyBullet cell: the MuJoCo calibration's manoeuvres hold, turn and drop parts 1, 2 and 3.

The shared physics is specified in ``test_physics.py``; here is what PyBullet needs checked rather
than trusted: the combined friction at the slip onsets, creep, the arm's mass distribution, and the
physics clients.
"""

import json
import math
import subprocess
import sys

import mujoco
import numpy as np
import pybullet
import pytest

from pivotctl import backends, manoeuvres
from pivotctl.backends.mujoco import MujocoBackend
from pivotctl.backends.pybullet import PybulletBackend
from pivotctl.manoeuvres import Manoeuvre, by_name, smooth
from pivotctl.scene import load_scene

SCENE = load_scene()
PARTS = ["1", "2", "3"]
G = -SCENE.sim.gravity


def test_reset_is_exact_and_repeatable_whatever_ran_before():
    """Bullet keeps contacts (warm-start impulses, friction anchors) across steps; a reset must forget them."""
    sim = PybulletBackend(SCENE, "2")
    probe = Manoeuvre("probe", "", 5.0, -3.0, manoeuvres.LOOSE_GRIP, 1.0, smooth(5.0, 25.0, 1.0))
    _, fresh = manoeuvres.run(PybulletBackend(SCENE, "2"), probe)
    manoeuvres.run(sim, by_name("hold"))
    start, a = manoeuvres.run(sim, probe)
    _, b = manoeuvres.run(sim, probe)
    assert [s.part_angle for s in a] == [s.part_angle for s in b] == [s.part_angle for s in fresh]
    assert start.time == 0.0 and start.arm_angle == pytest.approx(5.0)
    assert start.part_angle == pytest.approx(-3.0, abs=0.01)


def _release(sim, grip, part_angle=0.0, duration=1.0):
    """Grip the hanging part (or one ``part_angle`` off hanging) at ``grip``, let go, and return start and states."""
    start = sim.reset(0.0, part_angle, grip)
    sim.command(0.0, grip)
    return start, [sim.step() for _ in range(round(duration / sim.control_dt))]


def _grip_for_force(sim, force, part_angle=0.0):
    """The grip fraction whose settled fingertip force is ``force``: past contact the force is linear in the grip."""
    forces = []
    for grip in (0.25, 0.5):
        sim.reset(0.0, part_angle, grip)
        forces.append(sim.grip_force())
    return 0.25 + 0.25 * (force - forces[0]) / (forces[1] - forces[0])


@pytest.mark.parametrize("part", ["1", "3"])
def test_the_part_slides_out_at_the_scenes_sliding_friction(part):
    """Two fingertips hold m g at 2 * 0.85 * F; Bullet's product rule would give 0.72 and drop it above the onset."""
    sim = PybulletBackend(SCENE, part)
    onset = SCENE.part(part).mass * G / (2 * SCENE.contact.sliding)
    _, below = _release(sim, _grip_for_force(sim, 0.95 * onset))
    _, above = _release(sim, _grip_for_force(sim, 1.05 * onset))
    assert not below[-1].held
    assert all(s.held for s in above)
    assert sim.grip_force() == pytest.approx(1.05 * onset, rel=0.01)


@pytest.mark.parametrize("part", ["1", "3"])
def test_the_part_turns_at_the_scenes_torsional_friction(part):
    """Gravity's torque on a part 20 deg off hanging against the torsional capacity 2 * 0.004 * F."""
    sim, p = PybulletBackend(SCENE, part), SCENE.part(part)
    onset = p.mass * G * p.grasp_offset * math.sin(math.radians(20.0)) / (2 * SCENE.contact.torsional)
    start, below = _release(sim, _grip_for_force(sim, 0.9 * onset, 20.0), 20.0)
    assert start.part_angle - below[-1].part_angle > 2.0
    start, above = _release(sim, _grip_for_force(sim, 1.1 * onset, 20.0), 20.0)
    assert max(abs(s.part_angle - start.part_angle) for s in above) < 0.05


@pytest.mark.parametrize("part", PARTS)
def test_a_closed_grip_does_not_creep_during_the_sweep(part):
    """Friction anchors: without them the part creeps about 0.7 mm down the fingers in the 3 s sweep."""
    sim = PybulletBackend(SCENE, part)
    manoeuvres.run(sim, by_name("swing"))
    (px, _, pz), (x, y, z, w) = pybullet.getBasePositionAndOrientation(sim._part, physicsClientId=sim._client)
    q, d = math.radians(sim.state().arm_angle), SCENE.part(part).grasp_offset
    grasp = np.array([px + 2 * (x * z + w * y) * d, pz + (1 - 2 * (x * x + y * y)) * d])
    tips = SCENE.arm.tool_length * np.array([-math.sin(q), -math.cos(q)])
    assert np.linalg.norm(grasp - tips) < 1e-4


@pytest.mark.parametrize("arm_angle", [0.0, 25.0])
def test_the_arm_has_mujocos_mass_matrix_and_gravity_torques(arm_angle):
    """The fingers carry the armature on their slides only: joint R feels the same inertia and weight as in MuJoCo."""
    mj, pb = MujocoBackend(SCENE, "1"), PybulletBackend(SCENE, "1")
    mj.reset(arm_angle, 0.0, 1.0)
    pb.reset(arm_angle, 0.0, 1.0)
    full = np.zeros((mj.model.nv, mj.model.nv))
    mujoco.mj_fullM(mj.model, mj.data, full)
    q = [s[0] for s in pybullet.getJointStates(pb._arm, [0, 1, 2], physicsClientId=pb._client)]
    assert np.allclose(pybullet.calculateMassMatrix(pb._arm, q, physicsClientId=pb._client), full[:3, :3], rtol=1e-6)
    gravity = pybullet.calculateInverseDynamics(pb._arm, q, [0.0] * 3, [0.0] * 3, physicsClientId=pb._client)
    mj.data.qvel[:] = 0.0
    mujoco.mj_forward(mj.model, mj.data)
    assert np.allclose(gravity, mj.data.qfrc_bias[:3], rtol=1e-6, atol=1e-9)


def test_model_is_generated_from_the_scene():
    sim = PybulletBackend(SCENE, "3")
    c = sim._client
    assert pybullet.getPhysicsEngineParameters(physicsClientId=c)["fixedTimeStep"] == SCENE.sim.physics_dt
    assert pybullet.getDynamicsInfo(sim._part, -1, physicsClientId=c)[0] == SCENE.part("3").mass
    tip = pybullet.getDynamicsInfo(sim._arm, 1, physicsClientId=c)
    assert tip[1] == SCENE.contact.sliding and tip[6] == SCENE.contact.rolling and tip[7] == SCENE.contact.torsional
    assert tip[0] == SCENE.gripper.finger_mass + SCENE.gripper.armature
    radius = pybullet.getCollisionShapeData(sim._arm, 1, physicsClientId=c)[0][3][0]
    assert radius == SCENE.gripper.tip_radius


def test_registry_builds_it_by_name_and_close_frees_its_own_client():
    assert "pybullet" in backends.names()
    a, b = backends.make("pybullet", SCENE, part="2"), backends.make("pybullet", SCENE, part="2", actuator="torque")
    assert isinstance(a, PybulletBackend) and a._client != b._client
    b.reset(0.0, 0.0, 1.0)
    b.command(1.0, 1.0)
    before = a.reset(0.0, 0.0, 1.0)
    b.step(20)
    assert a.state() == before  # stepping one client leaves the other untouched
    a.close()
    a.close()  # closing twice is harmless
    assert not pybullet.getConnectionInfo(a._client)["isConnected"]
    assert pybullet.getConnectionInfo(b._client)["isConnected"]
    b.close()


def test_loading_the_backend_prints_no_banner_and_keeps_stdout_and_stderr():
    code = """import sys
print("out before", flush=True)
print("err before", file=sys.stderr, flush=True)
import pivotctl.backends.pybullet
print("out after")
print("err after", file=sys.stderr)
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert result.stdout == "out before\nout after\n" and result.stderr == "err before\nerr after\n"


def test_an_eval_on_pybullet_workers_prints_no_banner():
    result = subprocess.run([sys.executable, "-m", "pivotctl", "eval", "--controller", "scripted", "--backend", "pybullet",
                             "--parts", "1,2", "--targets", "10", "--runs", "1", "--workers", "2", "--json"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "pybullet build time" not in result.stdout + result.stderr and result.stderr == ""
    assert {c["backend"] for c in json.loads(result.stdout)["cells"]} == {"pybullet"}
