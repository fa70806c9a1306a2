"""mkdocs hook: the pages whose text comes from elsewhere at build time.

- ``reference/cli.md``: every command's and subcommand's ``--help``, rendered from the typer app itself, so
  that the reference cannot drift from the options the CLI takes.
- ``benchmarks/latest.md``: BENCHMARKS.md from the repository's root, one file read on GitHub and on the
  site alike, its links rewritten to where the page lies.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import typer.main

from pivotctl.cli import app

CLI_MARKER = "<!-- cli-reference -->"
BENCHMARKS_MARKER = "<!-- BENCHMARKS.md -->"
ROOT = Path(__file__).resolve().parents[2]
HELP_WIDTH = 100


def commands() -> Iterator[tuple[str, Any, Any]]:
    """Each command of the app, depth first: its full name (``pivotctl emulate egm``), the click command and
    the context its help is rendered in (a child of its group's, so that the usage line names the path)."""
    root = typer.main.get_command(app)
    context = root.context_class(root, info_name="pivotctl", terminal_width=HELP_WIDTH, max_content_width=HELP_WIDTH)
    stack = [("pivotctl", root, context)]
    while stack:
        name, command, context = stack.pop(0)
        yield name, command, context
        for sub in getattr(command, "list_commands", lambda _: [])(context):
            child = command.get_command(context, sub)
            stack.append((f"{name} {sub}", child, child.context_class(child, info_name=sub, parent=context)))


def cli_reference() -> str:
    """The CLI reference as markdown: a section per command with its help as click prints it."""
    sections = []
    for name, command, context in commands():
        sections.append(f"## `{name}`\n\n```text\n{command.get_help(context)}\n```\n")
    return "\n".join(sections)


def benchmarks_latest(depth: int) -> str:
    """BENCHMARKS.md with its repository-relative links (``docs/...``) made relative to a page ``depth``
    folders down in the docs."""
    text = (ROOT / "BENCHMARKS.md").read_text(encoding="utf-8")
    return text.replace("](docs/", "](" + "../" * depth)


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    """mkdocs' event for each page's markdown: the markers become the generated text."""
    if CLI_MARKER in markdown:
        markdown = markdown.replace(CLI_MARKER, cli_reference())
    if BENCHMARKS_MARKER in markdown:
        depth = len(Path(page.file.src_uri).parts) - 1
        markdown = benchmarks_latest(depth)  # the whole page: what follows the marker is for GitHub's reader
    return markdown
