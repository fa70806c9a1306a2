"""The ``pivotctl`` command line: one typer app, each command in its module under :mod:`pivotctl.commands`.

Importing this module (and any command's ``--help``) loads typer and pivotctl's light modules only;
each command imports torch, the simulators or rerun when it runs. The choices an option's help names
(:data:`pivotctl.commands.common.CHOICES`) are read as a help is shown, not as the commands are built.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import TYPE_CHECKING, Annotated, Any

import typer
from typer.core import TyperCommand

from pivotctl.commands.common import with_choices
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

if TYPE_CHECKING:
    from typer._click import Context, HelpFormatter  # the vendored click that typer's commands extend


class _Command(TyperCommand):
    """A command whose help names each argument as click does, in capitals: POLICY, [POLICY] where it may be
    left out, SOURCE... where it takes several; in the usage line and the list of arguments alike. typer
    writes {policy} in the usage line, which reads as a placeholder left to fill, and lists an argument with
    its Python type (<list[Path]>); the argument's help says what it takes. The choices an option's help names
    by a field of :data:`~pivotctl.commands.common.CHOICES` are filled in here, as the help is shown."""

    def collect_usage_pieces(self, ctx: Context) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        for param in self.get_params(ctx):
            if param.param_type_name == "argument":
                pieces.append(_argument_name(param) if param.required else f"[{_argument_name(param)}]")
        return pieces

    def invoke(self, ctx: Context) -> Any:
        """Run the command; a Ctrl-C that no part of it turned into its own line ends in one line and exit 130
        (typer would end it with 130 and nothing said)."""
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt:
            typer.echo("pivotctl: interrupted", err=True)
            raise typer.Exit(130) from None

    def format_options(self, ctx: Context, formatter: HelpFormatter) -> None:
        for title, kind in (("Arguments", "argument"), ("Options", "option")):
            rows = [(_argument_name(param) if kind == "argument" else record[0], with_choices(record[1]))
                    for param in self.get_params(ctx)
                    if param.param_type_name == kind and (record := param.get_help_record(ctx)) is not None]
            if rows:
                with formatter.section(title):
                    formatter.write_dl(rows)


def _argument_name(param: Any) -> str:
    """An argument's name in help: its metavar (else its name in capitals), with "..." if it takes several."""
    return (param.metavar or param.name.upper()) + ("..." if param.nargs != 1 else "")


def _summary(command: Callable[..., Any]) -> str:
    """The first paragraph of a command's docstring, on one line: the list of commands shows it whole, where
    click would cut it short with "..." to the terminal's width."""
    return " ".join(inspect.getdoc(command).split("\n\n")[0].split())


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
app.add_typer(emulate_app, name="emulate", short_help=emulate_app.info.help)
for registered in (*app.registered_commands, *emulate_app.registered_commands):  # before click builds them, on use
    registered.cls, registered.short_help = _Command, _summary(registered.callback)


def _print_version(given: bool) -> None:
    """``--version``: the installed distribution's version (its metadata, so it is the one pip reports)."""
    if given:
        from importlib import metadata  # only for --version: pivotctl --help loads it otherwise

        typer.echo(f"pivotctl {metadata.version('pivotctl')}")
        raise typer.Exit()


@app.callback()
def _options(
    version: Annotated[bool, typer.Option("--version", callback=_print_version, is_eager=True,
                                          help="Print pivotctl's version and exit.")] = False,
) -> None:
    """The options that come before a command."""


def main() -> None:
    """Console-script entry point: click's own usage errors also come out as one line, exit code 2."""
    try:
        code = app(standalone_mode=False)
    except KeyboardInterrupt:  # before a command runs (as it is parsed): a command's own is said by _Command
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
