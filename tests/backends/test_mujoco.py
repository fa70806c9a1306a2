"""What is particular to the MuJoCo backend: exact resets, the generated MJCF, the registry.

The physics every backend shares is specified in ``test_physics.py``.
"""

import numpy as np
import pytest

from pivotctl import backends, manoeuvres
from pivotctl.backends.mujoco import MujocoBackend, mjcf
from pivotctl.manoeuvres import Manoeuvre, smooth
from pivotctl.scene import load_scene

SCENE = load_scene()


def test_reset_is_exact_and_repeatable():
    sim = MujocoBackend(SCENE, "2")
    probe = Manoeuvre("probe", "", 5.0, -3.0, manoeuvres.LOOSE_GRIP, 1.0, smooth(5.0, 25.0, 1.0))
    start, a = manoeuvres.run(sim, probe)
    _, b = manoeuvres.run(sim, probe)
    assert [s.part_angle for s in a] == [s.part_angle for s in b]
    assert start.time == 0.0 and start.arm_angle == pytest.approx(5.0)
    assert start.part_angle == pytest.approx(-3.0, abs=0.01)


def test_model_is_generated_from_the_scene():
    xml = mjcf(SCENE, SCENE.part("3"), "torque")
    assert 'gear="20.0"' in xml and 'mass="1.27"' in xml and 'friction="0.85 0.004 0.0001"' in xml
    sim = MujocoBackend(SCENE, "1")
    assert sim.model.opt.timestep == SCENE.sim.physics_dt
    assert np.isclose(sim.model.actuator("R").gainprm[0], SCENE.arm.kp)


def test_registry_builds_backends_by_name_and_refuses_unknown_ones():
    assert "mujoco" in backends.names()
    assert isinstance(backends.make("mujoco", SCENE, part="2"), MujocoBackend)
    with pytest.raises(backends.UnknownBackendError, match="unknown backend 'gazebo'"):
        backends.get("gazebo")
