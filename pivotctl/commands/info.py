"""``pivotctl info``: the cell, the part catalog, the backends and the installed versions."""

from __future__ import annotations

import dataclasses
from importlib import metadata

import typer
from rich.table import Table

import pivotctl
from pivotctl import jsonout
from pivotctl.commands.common import JsonOption, SceneOption, bad_input, console

DEPENDENCIES = ("mujoco", "pybullet", "gymnasium", "stable-baselines3", "torch", "onnxruntime", "ruckig", "rerun-sdk",
                "typer", "rich", "numpy", "matplotlib", "pydantic")


def versions() -> dict[str, str]:
    """pivotctl's version and its dependencies', read from the installed metadata (nothing imported)."""
    found = {"pivotctl": pivotctl.__version__}
    for name in DEPENDENCIES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found


def info(scene: SceneOption = None, as_json: JsonOption = False) -> None:
    """Show the cell, the part catalog, the backends and the installed versions.

    Examples:

    \b
        pivotctl info
        pivotctl info --scene my_cell.toml --json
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
    for section in ("arm", "gripper", "contact", "sim", "task", "randomize"):
        table = Table(title=section, show_header=False, title_justify="left")
        for key, value in report["scene"][section].items():
            table.add_row(key, str(value))
        console.print(table)
    parts = Table("part", "length m", "width m", "thickness m", "mass kg", "grasp from top m", title="parts",
                  title_justify="left")
    for name, part in cell.parts.items():
        parts.add_row(name, *(str(v) for v in dataclasses.astuple(part)))
    console.print(parts)
    console.print(f"backends: {', '.join(report['backends'])}    env id: {pivotctl.ENV_ID}")
    console.print("versions: " + ", ".join(f"{k} {v}" for k, v in report["versions"].items()))
