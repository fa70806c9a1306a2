"""``pivotctl export``: write a trained policy as a folder that eval, rollout and deploy run with onnxruntime."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pivotctl import jsonout
from pivotctl.commands.common import JsonOption, bad_input

EXPORT_FOLDER = "export"
"""Default output: this folder beside the policy (``export-<name>`` for a zip other than ``policy.zip``)."""


def default_out(policy: Path) -> Path:
    """Where ``pivotctl export POLICY`` writes without ``--out``."""
    if policy.is_dir():
        return policy / EXPORT_FOLDER
    return policy.parent / (EXPORT_FOLDER if policy.name == "policy.zip" else f"{EXPORT_FOLDER}-{policy.stem}")


def export(
    policy: Annotated[Path, typer.Argument(help="Run folder, policy .zip or checkpoint to export.")],
    out: Annotated[Path | None, typer.Option(help="Folder to write (default: export/ beside the policy).")] = None,
    force: Annotated[bool, typer.Option(help="Replace an existing folder at --out.")] = False,
    as_json: JsonOption = False,
) -> None:
    """Export a policy: policy.onnx, its contract (policy.json) and a NOTE, checked against the original.

    The folder runs with onnxruntime alone: eval, rollout and deploy accept it in place of the run
    folder, and deploying it loads neither torch nor stable-baselines3. Before anything is written,
    the exported actions are compared with stable-baselines3's on 10 000 observations (at most 1e-5 apart).

    Examples:

    \b
        pivotctl export examples/policy-randomized
        pivotctl export runs/position-part1-seed0/best.zip --out exported/best
        pivotctl deploy examples/policy-deploy/export --target 20
    """
    from pivotctl.export import export_policy
    from pivotctl.policy import EXPORTED_CONTRACT, EXPORTED_MODEL, load_policy

    out = out or default_out(policy)
    with bad_input():
        learned = load_policy(policy)
        record = export_policy(learned, out, force=force)
    report = {"policy": str(learned.path), "out": str(out), "files": [EXPORTED_MODEL, EXPORTED_CONTRACT, "NOTE.md"],
              "observation_size": record["contract"]["observation_size"], "check": record["check"]}
    if as_json:
        typer.echo(jsonout.dumps(report))
        return
    check = record["check"]
    typer.echo(f"exported {learned.path} -> {out}: {', '.join(report['files'])}; "
               f"{check['observations']:,} observations checked, largest difference {check['max_abs_difference']:.2g}")
