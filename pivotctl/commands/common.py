"""What every command shares: the one-line refusal and the ``--json`` option."""

from __future__ import annotations

from typing import Annotated, NoReturn

import typer

JsonOption = Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")]


def fail(message: str) -> NoReturn:
    """Report bad input in one line (a message's line breaks folded) and exit with code 2."""
    typer.echo(f"pivotctl: error: {' '.join(message.split())}", err=True)
    raise typer.Exit(2)
