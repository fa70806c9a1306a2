"""The mock robot checks every setpoint as a real controller does, and holds when it stops."""

import math
import time

import numpy as np
import pytest

from pivotctl import backends
from pivotctl.robots.cell import CellJoints
from pivotctl.robots.driver import DriverFault, ProtectiveStop
from pivotctl.robots.limits import cell_limits
from pivotctl.robots.mock import MockDriver
from pivotctl.robots.sensor import MockPartSensor
from pivotctl.scene import load_scene

SCENE = load_scene()
LIMITS = cell_limits(SCENE)
STEP = LIMITS.array("max_velocity") * LIMITS.period
"""The largest setpoint change per cycle at maximum velocity."""


def robot(**options) -> MockDriver:
    plant = backends.make("mujoco", SCENE, part="1")
    plant.reset()
    arm = MockDriver(plant, LIMITS, CellJoints(SCENE, "1"), **options)
    arm.connect()
    return arm


def ramp(arm: MockDriver, cycles: int, per_cycle: float) -> np.ndarray:
    """Stream joint R away from the held setpoint by ``per_cycle`` rad each cycle."""
    setpoint = arm.read().commanded
    for _ in range(cycles):
        setpoint = setpoint + np.array([per_cycle, 0.0])
        arm.write(setpoint)
        arm.wait()
    return setpoint


def test_the_plant_follows_a_smooth_ramp():
    arm = robot()
    setpoint = ramp(arm, 200, 0.5 * STEP[0])
    for _ in range(300):
        arm.write(setpoint)
        arm.wait()
    assert arm.fault is None and arm.cycles == 500
    assert arm.read().position[0] == pytest.approx(setpoint[0], abs=math.radians(2.5))  # the P servo's droop under load


@pytest.mark.parametrize(("setpoint", "reason"), [
    (lambda here: here + np.array([0.05, 0.0]), "joint R first setpoint is 0.05 from the held setpoint"),
    (lambda here: here + np.array([0.0, math.nan]), "not a finite vector"),
    (lambda here: np.array([1.0, here[1]]), "joint R setpoint 1 is beyond its limits"),
    (lambda here: np.array([here[0]]), "not a finite vector of 2 joint positions"),
])
def test_a_bad_first_setpoint_is_a_protective_stop(setpoint, reason):
    arm = robot()
    with pytest.raises(ProtectiveStop, match=reason):
        arm.write(setpoint(arm.read().commanded))
    assert arm.stopped and arm.fault.startswith("protective stop")


def test_a_jump_beyond_max_velocity_times_the_cycle_stops_the_robot_which_then_holds():
    arm = robot()
    setpoint = ramp(arm, 50, 0.9 * STEP[0])
    with pytest.raises(ProtectiveStop, match="joint R setpoint jumps"):
        arm.write(setpoint + np.array([1.5 * STEP[0], 0.0]))
    held = arm.read().position
    for _ in range(100):
        arm.wait()
    assert arm.read().position[0] == pytest.approx(held[0], abs=math.radians(1.0))
    with pytest.raises(ProtectiveStop):
        arm.write(arm.read().commanded)


@pytest.mark.parametrize("how", ["a cycle missed", "the client's stream moved on"])
def test_after_a_lost_setpoint_the_next_may_move_as_far_as_the_time_since_the_held_one_allows(how):
    arm = robot()
    setpoint = ramp(arm, 20, 0.9 * STEP[0]) + np.array([1.8 * STEP[0], 0.0])  # two cycles' worth
    if how == "a cycle missed":
        arm.wait()
        arm.write(setpoint)
    else:
        arm.write(setpoint, stream_cycles=2)
    with pytest.raises(ProtectiveStop, match=r"more than max velocity x 2 cycles"):
        arm.wait()
        arm.write(setpoint + np.array([2.5 * STEP[0], 0.0]), stream_cycles=2)


def test_missed_cycles_hold_the_last_setpoint_and_the_watchdog_stops_the_robot():
    arm = robot(watchdog=10)
    ramp(arm, 5, 0.5 * STEP[0])
    for _ in range(9):
        arm.wait()
    assert arm.late_cycles == 9 and arm.fault is None
    arm.wait()
    assert arm.fault == "protective stop: watchdog: no setpoint for 10 cycles (20 ms)"


def test_latency_delays_every_setpoint_by_whole_cycles():
    traces = {}
    for latency in (0, 3):
        arm = robot(latency=latency)
        setpoint, trace = arm.read().commanded, []
        for _ in range(30):
            setpoint = setpoint + np.array([0.9 * STEP[0], 0.0])
            arm.write(setpoint)
            arm.wait()
            trace.append(arm.read().position[0])
        traces[latency] = np.array(trace)
    assert traces[0][-1] > traces[0][0] + 0.01
    assert traces[3][3:] == pytest.approx(traces[0][:-3], abs=1e-6)  # the plant barely settles in 3 held cycles


def test_measurement_noise_has_the_stated_spread():
    arm = robot(noise=math.radians(0.1), seed=3)
    readings = np.array([arm.read().position[0] for _ in range(2000)])
    assert math.degrees(readings.std()) == pytest.approx(0.1, rel=0.1)


def test_in_real_time_a_silent_client_trips_the_watchdog_on_the_wall_clock():
    arm = robot(realtime=True, watchdog=25)
    ramp(arm, 5, 0.5 * STEP[0])
    time.sleep(0.2)
    with pytest.raises(ProtectiveStop, match="watchdog"):
        arm.write(arm.read().commanded)
    assert arm.late_cycles >= 25


def test_in_real_time_the_silence_is_the_watchdog_on_the_wall_clock_and_the_robot_stops_past_it():
    arm = robot(realtime=True, watchdog=25)
    assert arm.silence == pytest.approx(25 * LIMITS.period)
    setpoint = ramp(arm, 5, 0.5 * STEP[0])
    time.sleep(0.5 * arm.silence)  # silent for half of it: the robot holds and then follows again
    arm.write(setpoint)
    arm.wait()
    assert arm.fault is None
    time.sleep(arm.silence + 2 * LIMITS.period)
    with pytest.raises(ProtectiveStop, match="watchdog"):
        arm.write(setpoint)


def test_in_lock_step_wall_time_does_not_matter():
    arm = robot(watchdog=25)
    assert arm.silence is None
    setpoint = ramp(arm, 5, 0.5 * STEP[0])
    time.sleep(0.1)  # twice the watchdog's cycles on the wall clock, none on the plant's
    arm.write(setpoint)
    assert arm.fault is None and arm.late_cycles == 0


def test_writing_after_stop_is_refused():
    arm = robot()
    arm.stop()
    with pytest.raises(DriverFault, match="streaming has ended"):
        arm.write(arm.read().commanded)


def test_the_part_sensor_reads_the_plant_with_its_delay():
    arm = robot()
    sensor, late = MockPartSensor(arm), MockPartSensor(arm, delay=20)
    setpoint = arm.read().commanded
    for _ in range(40):
        setpoint = setpoint + np.array([0.9 * STEP[0], 0.0])
        arm.write(setpoint)
        arm.wait()
    now, before = sensor.read(), late.read()
    assert now.held and now.angle == pytest.approx(arm.plant.state().part_angle)
    assert before.angle == pytest.approx(arm.plant_state(20).part_angle) and before.angle != now.angle
