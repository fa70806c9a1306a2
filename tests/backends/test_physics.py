"""Physics every backend must show with the one shared calibration, for parts 1, 2 and 3.

The manoeuvres are those of :mod:`pivotctl.manoeuvres`, played on each backend directly.
"""

import pytest

from pivotctl import backends, manoeuvres
from pivotctl.manoeuvres import Manoeuvre, by_name, still
from pivotctl.scene import load_scene

SCENE = load_scene()
PARTS = ["1", "2", "3"]
BACKENDS = ["mujoco", "pybullet"]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("part", PARTS)
@pytest.mark.parametrize("offset", [20.0, -20.0])
def test_closed_grip_holds_a_part_gripped_off_its_hanging_angle(backend, part, offset):
    sim = backends.make(backend, SCENE, part=part)
    hold = by_name("hold")
    start, states = manoeuvres.run(sim, Manoeuvre("hold", "", 0.0, offset, 1.0, hold.duration, hold.arm))
    assert states[-1].time == pytest.approx(5.0)
    assert all(s.held for s in states)
    assert max(abs(s.part_angle - start.part_angle) for s in states) < 0.5
    assert sim.grip_force() > 50.0


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("part", PARTS)
def test_closed_grip_carries_the_part_through_a_smooth_sweep_of_the_range(backend, part):
    start, states = manoeuvres.run(backends.make(backend, SCENE, part=part), by_name("swing"))
    assert states[-1].arm_angle > 35.0 and start.arm_angle < -35.0  # the sweep really happened
    assert all(s.held for s in states)
    assert max(abs(s.part_angle - start.part_angle) for s in states) < 2.0


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("part", PARTS)
def test_partly_opened_grip_lets_the_part_turn_without_a_drop(backend, part):
    start, states = manoeuvres.run(backends.make(backend, SCENE, part=part), by_name("loose"))
    assert all(s.held for s in states)
    assert abs(states[-1].part_angle - start.part_angle) > 10.0
    hanging = -states[-1].arm_angle  # gravity keeps the part hanging while the gripper turns under it
    assert abs(states[-1].part_angle - hanging) < abs(start.part_angle - hanging)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("part", PARTS)
def test_fully_open_grip_drops_the_part_and_the_state_says_so(backend, part):
    sim = backends.make(backend, SCENE, part=part)
    _, states = manoeuvres.run(sim, by_name("open"))
    assert not states[-1].held
    assert sim.grip_force() == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("actuator", ["position", "torque"])
@pytest.mark.parametrize("part", PARTS)
def test_joint_r_never_leaves_its_range(backend, actuator, part):
    """Bang-bang commands at full scale, the harshest a policy can send."""
    full = SCENE.arm.joint_limit_deg if actuator == "position" else 1.0
    bang = Manoeuvre("bang", "", 0.0, 0.0, 1.0, 3.0, lambda t: full if int(t / 0.7) % 2 == 0 else -full)
    _, states = manoeuvres.run(backends.make(backend, SCENE, part=part, actuator=actuator), bang)
    assert max(abs(s.arm_angle) for s in states) <= SCENE.arm.joint_limit_deg
    assert max(abs(s.arm_angle) for s in states) > 0.9 * SCENE.arm.joint_limit_deg


@pytest.mark.parametrize("backend", BACKENDS)
def test_position_servo_settles_near_its_setpoint(backend):
    sim = backends.make(backend, SCENE, part="1")
    _, states = manoeuvres.run(sim, Manoeuvre("step", "", 0.0, 0.0, 1.0, 2.0, still(20.0)))
    assert states[-1].arm_angle == pytest.approx(20.0, abs=1.5)  # a P servo sags a little under gravity
    assert abs(states[-1].arm_velocity) < 1.0
