"""The ``pivotctl`` command line: one typer app, each command in its module under :mod:`pivotctl.commands`.

Importing this module (and any command's ``--help``) loads typer and pivotctl's light modules only;
each command imports torch, the simulators or rerun when it runs.
"""

from __future__ import annotations

import typer

from pivotctl.commands.deploy import deploy
from pivotctl.commands.emulate import emulate_app
from pivotctl.commands.evaluate import eval_command
from pivotctl.commands.export import export
from pivotctl.commands.info import info
from pivotctl.commands.parity import parity
from pivotctl.commands.plot import plot
from pivotctl.commands.rollout import rollout
from pivotctl.commands.train import train
from pivotctl.commands.tune import tune

app = typer.Typer(
    help="Teach industrial robots in-hand pivoting: simulate, train, evaluate and deploy.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # click's plain help: flags without a "<bool>" type, no boxes to wrap at 80 columns
    add_completion=False,
)
for command in (info, rollout, train, tune, plot, parity):
    app.command()(command)
app.command("eval")(eval_command)
app.command()(deploy)
app.command()(export)
app.add_typer(emulate_app, name="emulate")


def main() -> None:
    """Console-script entry point: click's own usage errors also come out as one line, exit code 2."""
    try:
        code = app(standalone_mode=False)
    except KeyboardInterrupt:
        typer.echo("pivotctl: interrupted", err=True)
        code = 130
    except Exception as exc:
        # typer vendors click, so its exception classes are matched by what they carry, not by import.
        if not (hasattr(exc, "format_message") and hasattr(exc, "exit_code")):
            raise
        if type(exc).__name__ == "NoArgsIsHelpError":
            exc.show()
        else:
            typer.echo(f"pivotctl: error: {exc.format_message()}", err=True)
        code = exc.exit_code
    raise SystemExit(code or 0)
