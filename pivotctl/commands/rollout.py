"""``pivotctl rollout``: one episode towards a target, by a learned policy or the scripted controller."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from pivotctl import jsonout
from pivotctl.commands.common import (
    BelievedOption,
    JsonOption,
    RecordOption,
    RobotOption,
    SceneOption,
    bad_input,
    believed_name,
    believed_scene,
    check_choice,
    check_named,
    check_rrd,
    check_seed,
    console,
    fail,
    say,
)
from pivotctl.specs import Overrides, check_target
from pivotctl.tunings import SCRIPTED

if TYPE_CHECKING:
    from pivotctl.policy import PolicyFiles
    from pivotctl.runs import EnvSpec

CONTROLLERS = ("policy", SCRIPTED)


def rollout(
    policy: Annotated[Path | None, typer.Argument(metavar="POLICY", help="Run folder, policy .zip or exported folder "
                                                                         "(with --controller policy).")] = None,
    target: Annotated[float, typer.Option(help="Target angle of the part relative to the gripper, deg.")] = 30.0,
    controller: Annotated[str | None, typer.Option(help=f"Who acts: {', '.join(CONTROLLERS)} (default: policy if a "
                                                        "POLICY is given, else scripted).")] = None,
    backend: Annotated[str, typer.Option(help="Simulator backend: {backends}.")] = "mujoco",
    part: Annotated[str | None, typer.Option(help="Catalog part held (1, 2, 3 or one from --scene; default: the "
                                                  "policy's, else 1).")] = None,
    scene: SceneOption = None,
    smoothing: Annotated[str | None, typer.Option(help="Setpoint shaping: none (each action at once, as in the "
                                                       "paper) or ruckig (as on the robot); default: the policy's, "
                                                       "else none.")] = None,
    robot: RobotOption = None,
    controller_scene: BelievedOption = None,
    seed: Annotated[int, typer.Option(help="Seed of the initial-state perturbation.")] = 0,
    record: RecordOption = None,
    as_json: JsonOption = False,
) -> None:
    """Run one episode to a target angle: error, steps, success and drop.

    The scripted controller tunes its grip for the cell it believes, by default the one it runs in:
    --controller-scene gives it another (examples/nominal.toml states the built-in cell, to believe
    it in a --scene that differs).

    Examples:

    \b
        pivotctl rollout
        pivotctl rollout --controller scripted --target 25
        pivotctl rollout --target -30 --part 2 --backend mujoco --json
        pivotctl rollout --target 20 --smoothing ruckig --record pivot.rrd
        pivotctl rollout examples/policy-deploy/export --target -25 --part 2
        pivotctl rollout --scene examples/held_out.toml --target 30
        pivotctl rollout --controller-scene examples/held_out.toml --target 30
    """
    check_named("--controller", controller)
    controller = check_choice("controller", controller or ("policy" if policy else SCRIPTED), CONTROLLERS)
    check_seed(seed)
    check_named("--part", part)
    with bad_input():
        spec, found = _setup(policy, controller, Overrides(scene=scene, part=part, backend=backend,
                                                           smoothing=smoothing, robot=robot))
        part, cell = spec.part, spec.scene
        believed = believed_scene(controller_scene, [part])
        check_target(spec, target)
        check_rrd(record)
        from pivotctl import rollout as episodes  # gymnasium, rerun, the simulator: once the options are checked
        from pivotctl.policy import open_policy
        from pivotctl.recording import Recording
        from pivotctl.scripted import ScriptedController

        actor = None if found is None else open_policy(found)
        env = spec.make(believed=believed)
        recording = Recording(record, "rollout") if record else None
        trace = recording.trace("rollout", cell, part) if recording else None
        result = episodes.rollout(env, actor or ScriptedController.for_env(env, believed), target, seed=seed,
                                  trace=trace)
        if recording:
            recording.close()
    report = {"controller": controller, "controller_scene": believed_name(controller_scene), "backend": backend,
              "part": part, "smoothing": "none" if spec.smoothing is None else "ruckig", "seed": seed} | result.as_dict()
    if record:
        report["recording"] = str(record)
    if as_json:
        typer.echo(jsonout.dumps(report))
        return
    from rich.table import Table

    table = Table(show_header=False)
    for key, value in report.items():
        table.add_row(key, f"{value:.3f}" if isinstance(value, float) else str(value))
    console().print(table)
    if record:
        say(f"recorded to {record} (open it with: rerun {record})")


def _setup(policy: Path | None, controller: str, overrides: Overrides) -> tuple[EnvSpec, PolicyFiles | None]:
    """The env of ``rollout`` and the files of the learned policy that acts in it, read as data (None: the scripted
    controller, whose smoothing is none unless asked for)."""
    from pivotctl.specs import resolve_spec

    if controller == SCRIPTED:
        if policy is not None:
            fail("a POLICY acts with --controller policy; drop it for --controller scripted")
        return resolve_spec(None, dataclasses.replace(overrides, smoothing=overrides.smoothing or "none")), None
    if policy is None:
        fail("--controller policy needs a POLICY (run folder, policy .zip or exported folder)")
    from pivotctl.policy import check_contract, read_policy

    found = read_policy(policy)
    spec = resolve_spec(found.spec, overrides)
    check_contract(found, spec)
    return spec, found
