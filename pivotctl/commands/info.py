"""``pivotctl info``: the cell, the part catalog, the backends and the installed versions."""

from __future__ import annotations

import dataclasses

import typer

import pivotctl
from pivotctl import jsonout
from pivotctl.commands.common import JsonOption, SceneOption, bad_input, console

DEPENDENCIES = ("mujoco", "pybullet", "gymnasium", "stable-baselines3", "torch", "onnxruntime", "ruckig", "rerun-sdk",
                "typer", "rich", "numpy", "matplotlib", "pydantic")


def versions() -> dict[str, str]:
    """pivotctl's version and its dependencies', read from the installed metadata (nothing imported)."""
    from importlib import metadata

    found = {"pivotctl": pivotctl.__version__}
    for name in DEPENDENCIES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found


def info(scene: SceneOption = None, as_json: JsonOption = False) -> None:
    """Show the cell, part catalog, backends and installed versions.

    Examples:

    \b
        pivotctl info
        pivotctl info --scene examples/nominal.toml --json
    """
    from pivotctl import backends
    from pivotctl.scene import load_scene, scene_to_dict

    with bad_input():
        cell = load_scene(scene)
    report = {"scene": scene_to_dict(cell), "backends": backends.names(), "env_id": pivotctl.ENV_ID,
              "versions": versions()}
    if as_json:
        typer.echo(jsonout.dumps(report))
        return
    from rich.table import Table

    out = console()
    for section in ("arm", "gripper", "contact", "sim", "task", "randomize"):
        table = Table(title=section, show_header=False, title_justify="left")
        for key, value in report["scene"][section].items():
            table.add_row(key, str(value))
        out.print(table)
    parts = Table("part", "length m", "width m", "thickness m", "mass kg", "grasp from top m", title="parts",
                  title_justify="left")
    for name, part in cell.parts.items():
        parts.add_row(name, *(str(v) for v in dataclasses.astuple(part)))
    out.print(parts)
    out.print(f"backends: {', '.join(report['backends'])}    env id: {pivotctl.ENV_ID}")
    out.print("versions: " + ", ".join(f"{k} {v}" for k, v in report["versions"].items()))
