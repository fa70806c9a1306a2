"""``pivotctl export``: write a trained policy as a folder that eval, rollout and deploy run with onnxruntime."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from pivotctl import jsonout
from pivotctl.commands.common import JsonOption, bad_input, fail

EXPORT_FOLDER = "export"
"""Default output: this folder beside the policy (``export-<name>`` for a zip other than ``policy.zip``)."""


def default_out(policy: Path) -> Path:
    """Where ``pivotctl export POLICY`` writes without ``--out``."""
    if policy.is_dir():
        return policy / EXPORT_FOLDER
    return policy.parent / (EXPORT_FOLDER if policy.name == "policy.zip" else f"{EXPORT_FOLDER}-{policy.stem}")


def source_folder(policy: Path) -> Path:
    """The folder of the run that ``policy`` comes from: the folder given, or the zip's (its run's, for a
    checkpoint in ``checkpoints/``), as :func:`pivotctl.policy.load_policy` finds the run file."""
    if policy.is_dir():
        return policy
    return policy.parent.parent if policy.parent.name == "checkpoints" else policy.parent


def check_out(policy: Path, out: Path, force: bool) -> None:
    """Refuse an ``--out`` whose replacement would destroy what export did not write: the run exported
    (or a folder holding it), a folder inside it but its default export, the working directory (or a
    folder holding it), and, without ``--force``, anything there already; with it, anything but an export
    (:func:`pivotctl.export.not_an_export`: exactly the files export writes, its contract among them).
    What is there is checked again when the export is swapped in (:func:`pivotctl.export.export_policy`)."""
    from pivotctl.export import not_an_export

    if not policy.exists():
        return  # no run to protect: loading it says what is missing
    source, where, here = source_folder(policy).resolve(), out.resolve(), Path.cwd().resolve()
    if where == source or where in source.parents:
        fail(f"--out {out} holds the policy it would export ({source}); choose a folder outside it")
    if source in where.parents and where != default_out(policy).resolve():
        fail(f"--out {out} lies inside the run folder {source}; export writes there only to its default "
             f"{default_out(policy)}; choose a folder outside it")
    if where == here or where in here.parents:
        fail(f"--out {out} is the working directory or holds it; choose a folder of its own")
    if not os.path.lexists(out):
        return
    if out.is_symlink() or not out.is_dir():
        fail(f"--out {out} is not a folder; export replaces only a folder it wrote")
    if not any(out.iterdir()):
        return  # an empty folder: nothing in it to lose
    if not force:
        fail(f"{out} already exists; choose another --out or pass --force to replace it")
    why = not_an_export(out)
    if why is not None:
        fail(f"--out {out} {why}; --force replaces only an exported folder (exactly what export writes): "
             "choose another --out")


def export(
    policy: Annotated[Path, typer.Argument(metavar="POLICY", help="Run folder, policy .zip or checkpoint to export.")],
    out: Annotated[Path | None, typer.Option(help="Folder to write (default: export/ beside the policy).")] = None,
    force: Annotated[bool, typer.Option(help="Replace the export at --out (a folder that holds only what "
                                                  "export writes; anything else is refused).")] = False,
    as_json: JsonOption = False,
) -> None:
    """Export a policy to ONNX, checked against the original.

    The folder holds policy.onnx, its contract (policy.json) and a NOTE, and runs with onnxruntime
    alone: eval, rollout and deploy accept it in place of the run folder, and deploying it loads
    neither torch nor stable-baselines3. Before anything is written,
    the exported actions are compared with stable-baselines3's on 10 000 observations (at most 1e-5 apart).

    Examples:

    \b
        pivotctl export examples/policy-deploy --out exported/deploy
        pivotctl export examples/policy-position-part1/policy.zip --out part1-onnx
        pivotctl deploy examples/policy-deploy/export --target 20
    """
    from pivotctl.export import EXPORTED_FILES, export_evaluation, export_policy
    from pivotctl.policy import open_policy, read_policy

    out = out or default_out(policy)
    check_out(policy, out, force)
    with bad_input():
        found = read_policy(policy)  # the policy's files, read as data before torch loads
        export_evaluation(found)
        learned = open_policy(found)
        record = export_policy(learned, out, force=force)
    report = {"policy": str(learned.path), "out": str(out), "files": list(EXPORTED_FILES),
              "observation_size": record["contract"]["observation_size"], "check": record["check"]}
    if as_json:
        typer.echo(jsonout.dumps(report))
        return
    check = record["check"]
    typer.echo(f"exported {learned.path} -> {out}: {', '.join(report['files'])}; "
               f"{check['observations']:,} observations checked, largest difference {check['max_abs_difference']:.2g}")
