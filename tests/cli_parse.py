"""A ``pivotctl`` command line parsed against the typer app as click parses it before running it, for the
tests that check command lines shown to a reader (the help's examples). ``tests`` is no package, so a test
loads this file by its path (see tests/pivotctl/test_help.py)."""

from __future__ import annotations

import shlex
from typing import Any

import typer.main

from pivotctl.cli import app


def parse(argv: tuple[str, ...]) -> tuple[str, Any]:
    """Parse a command line against the typer app as click would before running it (values converted and
    checked, nothing run); returns the command's full name and its parsed context. ``--help`` stops the
    parse where the help would print. Raises click's error for a line that does not parse."""
    command = typer.main.get_command(app)
    name, args, parent = "pivotctl", list(argv[1:]), None
    while hasattr(command, "list_commands") and args and args[0] in command.list_commands(None):
        parent = command.make_context(name, [], parent=parent, resilient_parsing=True)
        sub = args.pop(0)
        command, name = command.get_command(parent, sub), f"{name} {sub}"
    if "--help" in args:
        assert args == ["--help"], f"{shlex.join(argv)}: --help among other arguments"
        return name, None
    return name, command.make_context(name.rsplit(" ", 1)[-1], args, parent=parent)
