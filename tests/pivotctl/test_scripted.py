"""The scripted baseline: loosen, swing, clamp, hold."""

import dataclasses

import pytest

from pivotctl.env import PivotEnv
from pivotctl.robots.limits import cell_limits
from pivotctl.rollout import rollout
from pivotctl.scene import load_scene
from pivotctl.scripted import ScriptedController, loose_grip
from pivotctl.tunings import JUMPING, SMOOTHED, TILTED, TUNINGS, Tuning

TARGETS = [-40.0, -31.0, -20.0, -12.0, -5.0, 0.0, 3.0, 9.0, 18.0, 27.0, 35.0, 40.0]


@pytest.fixture(scope="module", params=["1", "2", "3"])
def env(request):
    return PivotEnv(part=request.param)


@pytest.mark.parametrize("target", TARGETS)
def test_scripted_baseline_reaches_and_holds_the_zone_on_every_catalog_part(env, target):
    result = rollout(env, ScriptedController.for_env(env), target, seed=int(target) + 100)
    assert result.success and not result.dropped
    assert result.steps < env.scene.task.max_steps
    assert abs(result.final_error) <= 3.0
    assert result.time_to_success == pytest.approx(result.steps * env.scene.sim.control_dt)


@pytest.mark.parametrize(("part", "target"), [("1", -40.0), ("3", 40.0), ("2", 0.0)])
def test_scripted_baseline_also_pivots_on_pybullet(part, target):
    env = PivotEnv(part=part, backend="pybullet")
    result = rollout(env, ScriptedController.for_env(env), target, seed=7)
    env.close()
    assert result.success and not result.dropped


def test_the_integral_push_breaks_static_friction_near_the_target():
    """At target 0 the part starts up to 0.5 deg off, which the proportional push alone cannot turn."""
    env = PivotEnv(part="1")
    proportional = Tuning(JUMPING.margin, integral=0.0, fine_margin=JUMPING.margin)
    for seed in (1, 5, 7):  # seeds whose initial error the proportional push leaves outside the zone
        assert rollout(env, ScriptedController.for_env(env), 0.0, seed=seed).success
        assert not rollout(env, ScriptedController(env.scene, "1", proportional), 0.0, seed=seed).success


def test_smoothed_setpoints_get_the_looser_grip_and_the_drawn_part_its_own():
    scene = load_scene()
    smoothed = ScriptedController.for_env(PivotEnv(smoothing=cell_limits(scene)))
    assert smoothed.grip_loose == loose_grip(scene, scene.part("1"), SMOOTHED.margin)
    assert smoothed.integral == SMOOTHED.integral < JUMPING.integral
    light = dataclasses.replace(scene.part("1"), mass=0.3)
    assert ScriptedController(scene, light).grip_loose == loose_grip(scene, light, JUMPING.margin)
    assert loose_grip(scene, light) < loose_grip(scene, scene.part("1"))


def test_loose_grip_grows_with_the_part_mass():
    scene = load_scene()
    grips = [loose_grip(scene, scene.part(p)) for p in ("2", "1", "3")]
    assert grips == sorted(grips) and 0.0 < grips[0] and grips[-1] < 1.0


def test_scripted_controller_needs_the_arm_angle():
    env = PivotEnv(observation="paper")
    obs, _ = env.reset(seed=0)
    controller = ScriptedController(env.scene)
    controller.reset(10.0)
    with pytest.raises(ValueError, match="full"):
        controller.act(obs)


def heavy_on_low_friction():
    """A cell whose parts are 1.3x heavier and whose friction is 0.75x the nominal (the catalog is wrong)."""
    scene = load_scene()
    parts = {name: dataclasses.replace(part, mass=1.3 * part.mass) for name, part in scene.parts.items()}
    return dataclasses.replace(scene, parts=parts, contact=dataclasses.replace(scene.contact, sliding=0.75 * 0.85))


def test_a_controller_that_believes_another_cell_grips_for_that_cell():
    nominal, real = load_scene(), heavy_on_low_friction()
    env = PivotEnv(scene=real, part="3")
    believing, oracle = ScriptedController.for_env(env, believed=nominal), ScriptedController.for_env(env)
    assert believing.grip_loose == loose_grip(nominal, nominal.part("3"), JUMPING.margin)
    assert oracle.grip_loose == loose_grip(real, real.part("3"), JUMPING.margin) > believing.grip_loose


def test_believing_the_nominal_cell_drops_parts_the_oracle_pivots():
    """Its grip is tuned for a lighter part on more friction: too loose to hold the real one."""
    env = PivotEnv(scene=heavy_on_low_friction(), part="3", smoothing=cell_limits(load_scene()))
    results = [(rollout(env, ScriptedController.for_env(env, believed=load_scene()), t, seed=1),
                rollout(env, ScriptedController.for_env(env), t, seed=1)) for t in (-29.0, 21.0, 35.0)]
    assert all(oracle.success for _, oracle in results)
    assert sum(believing.dropped for believing, _ in results) >= 2


def low_friction():
    """The held-out friction: 0.6 sliding, below every cell training draws (0.68-1.02)."""
    scene = load_scene()
    return dataclasses.replace(scene, contact=dataclasses.replace(scene.contact, sliding=0.6))


def test_the_tilted_tuning_tilts_far_targets_with_the_grip_closed_and_then_releases():
    scene = load_scene()
    env = PivotEnv(part="1", smoothing=cell_limits(scene))
    controller = ScriptedController.for_env(env, tuning=TILTED)
    obs, _ = env.reset(seed=0, options={"target": 33.0})
    controller.reset(33.0)
    actions = []
    for _ in range(80):
        actions.append(controller.act(obs))
        obs, *_ = env.step(actions[-1])
    tilt = [a for a in actions if a[1] == 1.0 and a[0] == pytest.approx(-33.0 / scene.arm.joint_limit_deg)]
    assert len(tilt) >= 10 and all(a[1] == 1.0 for a in actions[:len(tilt)])
    assert actions[len(tilt)][1] == pytest.approx(2 * loose_grip(scene, scene.part("1"), TILTED.release_margin) - 1)
    near = ScriptedController.for_env(env, tuning=TILTED)
    obs, _ = env.reset(seed=0, options={"target": 15.0})
    near.reset(15.0)
    assert near.act(obs)[1] == pytest.approx(2 * loose_grip(scene, scene.part("1"), TILTED.margin) - 1)


@pytest.mark.slow
def test_believing_the_nominal_friction_the_tilted_tuning_pivots_where_smoothed_stops_short():
    """At +-39 deg the arm is at its joint limit; on friction 0.6 the smoothed grip, even set for the
    true friction, leaves PyBullet's part 2 short of the zone, while the tilted part falls into it."""
    real = low_friction()
    env = PivotEnv(scene=real, part="2", backend="pybullet", smoothing=cell_limits(real))
    for target in (-39.0, 39.0):
        tilted = rollout(env, ScriptedController.for_env(env, believed=load_scene(), tuning=TILTED), target, seed=1000)
        oracle = rollout(env, ScriptedController.for_env(env), target, seed=1000)
        assert tilted.success and not tilted.dropped
        assert not oracle.success and not oracle.dropped
    env.close()


@pytest.mark.parametrize(("backend", "part", "target"), [("mujoco", "1", 39.0), ("mujoco", "2", -33.0),
                                                         ("pybullet", "2", 0.0), ("pybullet", "2", 9.0)])
def test_the_tilted_tuning_holds_the_low_friction_part_that_the_smoothed_one_believing_nominal_drops(backend, part, target):
    real = low_friction()
    env = PivotEnv(scene=real, part=part, backend=backend, smoothing=cell_limits(real))
    tilted = rollout(env, ScriptedController.for_env(env, believed=load_scene(), tuning=TILTED), target, seed=3)
    smoothed = rollout(env, ScriptedController.for_env(env, believed=load_scene()), target, seed=3)
    env.close()
    assert tilted.success and not tilted.dropped
    assert smoothed.dropped


def test_the_tunings_have_names():
    assert TUNINGS == {"jumping": JUMPING, "smoothed": SMOOTHED, "tilted": TILTED}
    assert TILTED.tilt_from is not None and JUMPING.tilt_from is None and SMOOTHED.clamp_lead is None
