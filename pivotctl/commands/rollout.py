"""``pivotctl rollout``: one episode towards a target, by a learned policy or the scripted controller."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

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
from pivotctl.scripted import SCRIPTED
from pivotctl.specs import Overrides, backend_names

if TYPE_CHECKING:
    from pivotctl.policy import LearnedPolicy
    from pivotctl.runs import EnvSpec

CONTROLLERS = ("policy", SCRIPTED)


def rollout(
    policy: Annotated[Path | None, typer.Argument(help="Run folder, policy .zip or exported folder (with "
                                                       "--controller policy).")] = None,
    target: Annotated[float, typer.Option(help="Target angle of the part relative to the gripper, deg.")] = 30.0,
    controller: Annotated[str | None, typer.Option(help=f"Who acts: {', '.join(CONTROLLERS)} (default: policy if a "
                                                        "POLICY is given, else scripted).")] = None,
    backend: Annotated[str, typer.Option(help=f"Simulator backend: {', '.join(backend_names())}.")] = "mujoco",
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
    """Run one episode towards a target angle and report final error, steps, success and drop.

    Examples:

    \b
        pivotctl rollout
        pivotctl rollout --controller scripted --target 25
        pivotctl rollout --target -30 --part 2 --backend mujoco --json
        pivotctl rollout --target 20 --smoothing ruckig --record pivot.rrd
        pivotctl rollout examples/policy-randomized/export --controller policy --target -25 --part 2
        pivotctl rollout --scene examples/held_out.toml --controller-scene my_cell.toml --target 30
    """
    from pivotctl import rollout as episodes
    from pivotctl.recording import Recording
    from pivotctl.scripted import ScriptedController

    check_named("--controller", controller)
    controller = check_choice("controller", controller or ("policy" if policy else SCRIPTED), CONTROLLERS)
    check_seed(seed)
    check_named("--part", part)
    with bad_input():
        spec, actor = _setup(policy, controller, Overrides(scene=scene, part=part, backend=backend,
                                                           smoothing=smoothing, robot=robot))
        part, cell = spec.part, spec.scene
        believed = believed_scene(controller_scene, [part])
        env = spec.make(believed=believed)
        env.check_target(target)
        check_rrd(record)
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
    table = Table(show_header=False)
    for key, value in report.items():
        table.add_row(key, f"{value:.3f}" if isinstance(value, float) else str(value))
    console.print(table)
    if record:
        say(f"recorded to {record} (open it with: rerun {record})")


def _setup(policy: Path | None, controller: str, overrides: Overrides) -> tuple[EnvSpec, LearnedPolicy | None]:
    """The env of ``rollout`` and the learned policy that acts in it (None: the scripted controller, whose
    smoothing is none unless asked for)."""
    from pivotctl.policy import check_contract, load_policy
    from pivotctl.specs import resolve_spec

    if controller == SCRIPTED:
        if policy is not None:
            fail("a POLICY acts with --controller policy; drop it for --controller scripted")
        return resolve_spec(None, dataclasses.replace(overrides, smoothing=overrides.smoothing or "none")), None
    if policy is None:
        fail("--controller policy needs a POLICY (run folder, policy .zip or exported folder)")
    learned = load_policy(policy)
    spec = resolve_spec(learned.spec, overrides)
    check_contract(learned, spec)
    return spec, learned
