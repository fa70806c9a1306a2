"""``pivotctl tune``: a grid search over training settings and seeds on Ray Tune, from the command line."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from pivotctl import jsonout
from pivotctl.commands.common import (
    JsonOption,
    bad_input,
    check_creatable,
    check_ray_address,
    console,
    percent,
    say,
)


def tune(
    config: Annotated[Path, typer.Argument(metavar="CONFIG", help="Tune file: base preset, env, steps per trial, "
                                                "fixed settings, ASHA's milestones and the search grid (see "
                                                "examples/tune.toml).")],
    out: Annotated[Path | None, typer.Option(help="Experiment folder: trials/NAME (one run folder per trial), "
                                                  "tune/ (Ray Tune's working state), summary.json. Default: "
                                                  "runs/tune-CONFIG.")] = None,
    address: Annotated[str | None, typer.Option(help="HOST:PORT of a running Ray cluster (ray start --head); "
                                                     "--out must then be on storage that every node sees at the "
                                                     "same path. Default: a local Ray on this machine's cores.")] = None,
    resume: Annotated[bool, typer.Option(help="Continue the interrupted experiment in --out from its run folders "
                                              "(read as data; Ray Tune's own state is not restored): unfinished and "
                                              "failed trials go on from their last checkpoints.")] = False,
    as_json: JsonOption = False,
) -> None:
    """Search training settings and seeds with Ray Tune: a run per trial.

    Each trial trains on one CPU; its periodic evaluations' success rate is the metric, by which
    ASHA stops weak trials early. Ctrl-C stops the experiment (exit code 130); --resume continues it.

    Examples:

    \b
        pivotctl tune examples/tune.toml --out runs/tune-lr
        pivotctl tune examples/tune.toml --out runs/tune-lr --resume
        pivotctl tune examples/tune.toml --address 10.0.0.5:6379 --out /nfs/tune
        pivotctl tune examples/tune.toml --out runs/tune-lr --json
    """
    from pivotctl import tune as tuning

    check_ray_address(address)
    out = out or Path("runs") / f"tune-{config.stem}"
    command = ["pivotctl", "tune", str(config), "--out", str(out), *(["--address", address] if address else [])]
    with bad_input():
        experiment = tuning.load_experiment(config)
        tuning.check_folder(experiment, out, resume)
        if not resume:
            check_creatable("--out", out, folder=True)
        if not as_json:
            trials = len(experiment.trials())
            typer.echo(f"pivotctl: {'resuming' if resume else 'running'} {trials} trial{'s' * (trials != 1)} of "
                       f"{experiment.steps:,} steps in {out} (Ray Tune's working state in {out / tuning.STATE})", err=True)
        summary = tuning.run(experiment, out, command, address=address, resume=resume, progress=not as_json)
    if as_json:
        typer.echo(jsonout.dumps(summary))
    else:
        _print_summary(summary)
    _exit(summary, config, out)


def _exit(summary: dict[str, Any], config: Path, out: Path) -> None:
    """Exit 130 for an interrupted experiment, 1 if a trial failed, each with one line saying how to go on."""
    trials = summary["trials"]
    again = f"pivotctl tune {config} --out {out} --resume"
    if not summary["complete"]:
        left = sum(t["status"] == "unfinished" for t in trials)
        typer.echo(f"pivotctl: interrupted with {left} of {len(trials)} trials unfinished; {again} continues", err=True)
        raise typer.Exit(130)
    failed = [t for t in trials if t["status"] == "error"]
    if failed:
        typer.echo(f"pivotctl: {len(failed)} of {len(trials)} trials failed (first: {failed[0]['name']}: "
                   f"{failed[0]['error']}); {again} runs them again", err=True)
        raise typer.Exit(1)


def _print_summary(summary: dict[str, Any]) -> None:
    """Per trial, per configuration, then the best configuration and where the summary went."""
    from rich.table import Table

    trials = Table("trial", "status", "best", "last", "steps", caption=f"run folders in {summary['experiment']}/trials")
    for t in summary["trials"]:
        trials.add_row(t["name"], t["status"], percent(t["best_success"]), percent(t["last_success"]), f"{t['steps']:,}")
    console().print(trials)
    configs = Table("configuration", "seeds", "success mean", "std", caption="each trial's best periodic evaluation")
    for g in summary["configs"]:
        configs.add_row(_spelt(g["config"]), ", ".join(map(str, g["seeds"])), percent(g["success_mean"]),
                        percent(g["success_std"]))
    console().print(configs)
    best = summary["best_config"]
    if best is not None:
        say(f"best configuration: {_spelt(best['config'])}, success {percent(best['success_mean'])} over "
            f"{best['evaluated']} seed{'s' * (best['evaluated'] != 1)}; best trial: {summary['best_trial']}")
    say(f"summary: {summary['experiment']}/summary.json")


def _spelt(config: dict[str, Any]) -> str:
    """A configuration as key=value pairs (the preset's own settings if the search varies only the seed)."""
    return ", ".join(f"{key}={value}" for key, value in config.items()) or "(the preset's)"
