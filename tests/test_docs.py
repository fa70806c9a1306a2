"""The documentation says what the tool does now: README.md and docs/ against the CLI as it is.

Every ``pivotctl`` command line in a ``bash`` block of README.md and docs/**/*.md must parse against the typer
app (its subcommands, options and arguments exist and take the values given), and the quick ones run as written;
every relative link resolves; README.md stays a front page; the CLI reference the site generates names every
command; and CI runs the README's test command as written. A ``text`` block is output, or a command recorded as
it was once run (the research log's), and is not parsed, except for the lines of a transcript (``$ pivotctl
...``), which show a command as it is typed now; so every fence must name its language.
"""

from __future__ import annotations

import importlib.util
import re
import shlex
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import typer.main

from pivotctl.cli import app

REPO = Path(__file__).resolve().parents[1]
PAGES = [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]
COMMAND_LANGUAGES = {"bash", "sh", "shell"}
README_MAX_LINES = 250

QUICK = [
    # Each runs as written in a few seconds here (measured: 0.2-5.4 s on the 2-core development machine).
    ("pivotctl --help", 0),
    ("pivotctl deploy --help", 0),
    ("pivotctl info", 0),
    ("pivotctl rollout", 0),
    ("pivotctl deploy examples/policy-deploy/export --target 25", 0),
    ("pivotctl deploy examples/policy-deploy/export --target -12 --part 2 --plant pybullet --latency 2 "
     "--sensor-noise 0.2 --sensor-delay 2", 0),
]
"""Documented commands run as written, with the exit status the docs give them (0: a success)."""


@dataclass(frozen=True)
class Fence:
    """A fenced code block: the page, the line its opening fence is on, its language and its lines."""

    page: Path
    line: int
    language: str
    lines: tuple[str, ...]


@dataclass(frozen=True)
class Command:
    """One ``pivotctl`` command line in a ``bash`` block, split as the shell splits it."""

    page: Path
    line: int
    argv: tuple[str, ...]

    def __str__(self) -> str:
        return f"{self.page.relative_to(REPO)}:{self.line}: {shlex.join(self.argv)}"


def fences(page: Path) -> Iterator[Fence]:
    """The fenced blocks of a markdown page (fences may be indented, as inside a list item)."""
    lines = page.read_text(encoding="utf-8").split("\n")
    opened: tuple[int, str] | None = None
    body: list[str] = []
    for number, line in enumerate(lines, start=1):
        stripped = line.strip()
        if not stripped.startswith("```"):
            if opened:
                body.append(line)
            continue
        if opened is None:
            opened, body = (number, stripped[3:].strip()), []
        elif stripped == "```":
            yield Fence(page, opened[0], opened[1], tuple(body))
            opened = None
    assert opened is None, f"{page}:{opened[0]}: a fence is never closed"


def commands(fence: Fence) -> Iterator[Command]:
    """The ``pivotctl`` command lines of a block: in a ``bash`` block every line, in any other the lines of a
    transcript (after a ``$`` prompt); continuation lines joined, comments dropped, and each part of a ``&&``
    or ``;`` chain taken on its own (``pip install ... && pivotctl rollout``)."""
    if fence.language in COMMAND_LANGUAGES:
        lines = list(fence.lines)
    else:
        lines = [line.strip()[2:] if line.strip().startswith("$ ") else "" for line in fence.lines]
    logical: list[tuple[int, str]] = []
    pending = ""
    for offset, line in enumerate(lines, start=1):
        if not pending:
            start = fence.line + offset
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        logical.append((start, pending + line))
        pending = ""
    for number, line in logical:
        words = shlex.split(line, comments=True)
        part: list[str] = []
        for word in [*words, "&&"]:
            if word in ("&&", ";", "||"):
                if part and part[0] == "pivotctl":
                    yield Command(fence.page, number, tuple(part))
                part = []
            else:
                part.append(word)


def documented_commands() -> list[Command]:
    """Every ``pivotctl`` command in README.md and the docs: the lines of ``bash`` blocks, and the prompted
    lines of transcripts in ``text`` blocks."""
    return [c for page in PAGES for fence in fences(page) for c in commands(fence)]


def parse(argv: tuple[str, ...]) -> tuple[str, Any]:
    """Parse a command line against the typer app as click would before running it (values converted and
    checked, nothing run); returns the command's full name and its parsed context. ``--help`` stops the
    parse where the help would print."""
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


def app_commands() -> list[str]:
    """Every command and subcommand of the typer app, by its full name, walked here independently of the
    reference's hook."""
    names, stack = [], [("pivotctl", typer.main.get_command(app))]
    while stack:
        name, command = stack.pop()
        names.append(name)
        for sub in getattr(command, "list_commands", lambda _: [])(None):
            stack.append((f"{name} {sub}", command.get_command(None, sub)))
    return names


def hook() -> ModuleType:
    """The mkdocs hook that renders the site's generated pages, loaded as mkdocs loads it (from its file)."""
    spec = importlib.util.spec_from_file_location("generated_pages", REPO / "docs" / "hooks" / "generated_pages.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def readme_test_command() -> str:
    """The quick start's command that installs the test extra and runs the suite."""
    quick_start = next(f for f in fences(REPO / "README.md") if f.language == "bash")
    (line,) = [line for line in quick_start.lines if "pytest" in line]
    return line


def test_every_fence_names_its_language() -> None:
    untagged = [f"{f.page.relative_to(REPO)}:{f.line}" for page in PAGES for f in fences(page) if not f.language]
    assert untagged == [], "a block is either a command (bash) or not one (text): name it"


def test_commands_come_from_bash_blocks_and_transcripts_only(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text("```bash\npivotctl train --steps 10 \\\n  --seed 1  # a comment\npip install x && pivotctl info\n```\n"
                    "```text\npivotctl train --preset an-old-one\n$ pivotctl eval examples/x\nsuccess: ...\n```\n")
    found = [c.argv for fence in fences(page) for c in commands(fence)]
    assert found == [("pivotctl", "train", "--steps", "10", "--seed", "1"), ("pivotctl", "info"),
                     ("pivotctl", "eval", "examples/x")]


def test_the_docs_have_commands_to_check() -> None:
    found = {c.argv[1] for c in documented_commands() if len(c.argv) > 1}
    assert {"train", "eval", "deploy", "emulate", "tune", "plot", "rollout", "info"} <= found


@pytest.mark.parametrize("command", documented_commands(), ids=str)
def test_documented_command_parses(command: Command, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(REPO)  # paths in the docs are relative to the repository, where a reader runs them
    try:
        parse(command.argv)
    except Exception as exc:  # click's errors come from typer's vendored copy: matched by what they carry
        message = exc.format_message() if hasattr(exc, "format_message") else repr(exc)
        pytest.fail(f"{command}: does not parse: {message}")


def test_a_command_that_does_not_exist_fails_to_parse() -> None:
    with pytest.raises(Exception, match="No such option"):
        parse(("pivotctl", "train", "--no-such-option"))
    with pytest.raises(Exception, match="Got unexpected extra argument"):
        parse(("pivotctl", "info", "stray"))


def test_the_quick_commands_are_documented() -> None:
    documented = {shlex.join(c.argv) for c in documented_commands()}
    missing = [line for line, _ in QUICK if line not in documented]
    assert missing == [], "a quick command is run as the docs write it: update the list with the docs"


@pytest.mark.slow
@pytest.mark.parametrize(("line", "status"), QUICK, ids=[line for line, _ in QUICK])
@pytest.mark.slow
def test_quick_command_runs_as_written(line: str, status: int, tmp_path: Path) -> None:
    (tmp_path / "examples").symlink_to(REPO / "examples")  # a fresh working directory beside the examples
    executable = Path(sys.executable).with_name("pivotctl")
    run = subprocess.run([str(executable), *shlex.split(line)[1:]], cwd=tmp_path, capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == status, f"{line}: exit {run.returncode}\n{run.stdout[-2000:]}\n{run.stderr[-2000:]}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["examples"], f"{line}: wrote into the working directory"


def test_the_cli_reference_names_every_command() -> None:
    reference = hook().cli_reference()
    for name in app_commands():
        assert f"## `{name}`" in reference, f"{name} has no section in the CLI reference"
        assert f"Usage: {name} " in reference, f"{name}'s help is not in the CLI reference"
    assert len(app_commands()) > 10


def test_the_cli_reference_page_is_generated() -> None:
    page = (REPO / "docs" / "reference" / "cli.md").read_text(encoding="utf-8")
    rendered = hook().on_page_markdown(page, None, None, None)
    assert hook().CLI_MARKER in page and "Usage: pivotctl emulate egm" in rendered


def test_readme_is_a_front_page() -> None:
    lines = (REPO / "README.md").read_text(encoding="utf-8").count("\n")
    assert lines <= README_MAX_LINES, f"README.md has {lines} lines: move the detail into docs/"


def test_ci_runs_the_readme_test_command_verbatim() -> None:
    command = readme_test_command()
    assert "python -m pytest -q -m slow" in command  # both tiers
    assert command in (REPO / ".ci" / "run").read_text(encoding="utf-8").split("\n")


def links(page: Path) -> Iterator[tuple[int, str]]:
    """The relative link and image targets of a page, outside code, with their line numbers."""
    text = page.read_text(encoding="utf-8")
    text = re.sub(r"```.*?```", lambda m: "\n" * m.group(0).count("\n"), text, flags=re.S)
    text = re.sub(r"`[^`\n]*`", "", text)
    for match in re.finditer(r"\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)", text):
        target = match.group(1)
        if not re.match(r"[a-z]+:", target) and not target.startswith("#"):
            yield text.count("\n", 0, match.start()) + 1, target


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_every_relative_link_resolves(page: Path) -> None:
    broken = [f"{line}: {target}" for line, target in links(page)
              if not (page.parent / target.split("#")[0]).exists()]
    assert broken == []


@pytest.mark.slow
def test_a_broken_link_is_found(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text("[there](there.md) and `[code](not-a-link.md)` and [web](https://example.org)\n")
    assert list(links(page)) == [(1, "there.md")]
