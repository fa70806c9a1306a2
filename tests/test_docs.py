"""The documentation says what the tool does now: README.md and docs/ against the CLI as it is.

Every ``pivotctl`` command line in a ``bash`` block of README.md and docs/**/*.md must parse against the typer
app (its subcommands, options and arguments exist and take the values given), and the quick ones run as written;
the recipes (``docs/check_recipes.py``) are well formed and the quick ones run as written, with the outcome they
state; every relative link resolves; README.md stays a front page; the CLI reference the site generates names every
command; and CI runs the README's test command as written. A ``text`` block is output, or a command recorded as
it was once run (the research log's), and is not parsed, except for the lines of a transcript (``$ pivotctl
...``), which show a command as it is typed now; so every fence must name its language.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import subprocess
import sys
import time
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
    or ``;`` chain, a pipe and a background job (``&``) taken on its own (``pip install ... && pivotctl rollout``),
    redirections left out."""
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
        redirected = False
        for word in [*words, "&&"]:
            if word in ("&&", ";", "||", "&", "|"):
                if part and part[0] == "pivotctl":
                    yield Command(fence.page, number, tuple(part))
                part, redirected = [], False
            elif redirected or word in (">", ">>", "2>", "2>&1", "<"):
                redirected = word in (">", ">>", "2>", "<")  # the word after it is the file, not an argument
            else:
                part.append(word)


def documented_commands() -> list[Command]:
    """Every ``pivotctl`` command in README.md and the docs: the lines of ``bash`` blocks, and the prompted
    lines of transcripts in ``text`` blocks."""
    return [c for page in PAGES for fence in fences(page) for c in commands(fence)]


def loaded(name: str, path: Path) -> ModuleType:
    """The module in ``path`` (``tests`` and ``docs`` are no packages), loaded from its file as ``name``."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # a dataclass of its own looks its module up
    spec.loader.exec_module(module)
    return module


parse = loaded("cli_parse", REPO / "tests" / "cli_parse.py").parse
"""A command line parsed against the typer app as click would, nothing run (``tests/cli_parse.py``)."""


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
    page.write_text("```bash\npivotctl train --steps 10 \\\n  --seed 1  # a comment\npip install x && pivotctl info\n"
                    "pivotctl emulate egm > log &\n```\n"
                    "```text\npivotctl train --preset an-old-one\n$ pivotctl eval examples/x\nsuccess: ...\n```\n")
    found = [c.argv for fence in fences(page) for c in commands(fence)]
    assert found == [("pivotctl", "train", "--steps", "10", "--seed", "1"), ("pivotctl", "info"),
                     ("pivotctl", "emulate", "egm"), ("pivotctl", "eval", "examples/x")]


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


def recipe_checker() -> ModuleType:
    """``docs/check_recipes.py``, which runs the recipes the docs give (loaded from its file, as it is run)."""
    return loaded("check_recipes", REPO / "docs" / "check_recipes.py")


MARKED = recipe_checker().every_recipe()
RECIPES = [recipe for recipe in MARKED if recipe.unchecked is None]
QUICK = [recipe for recipe in RECIPES if recipe.quick]


def test_the_docs_give_recipes_and_quick_ones_among_them() -> None:
    assert len(QUICK) >= 3 and len(RECIPES) > len(QUICK)
    assert all(recipe.outcome for recipe in RECIPES), "a recipe states what it shows"
    assert sum(1 for recipe in RECIPES if recipe.seconds) >= 5, "the recipes that take a while state how long"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_every_bash_block_is_a_recipe_or_says_why_it_is_not_run(page: Path) -> None:
    marked = {recipe.line for recipe in MARKED if recipe.page == page}
    unmarked = [line for line in recipe_checker().bash_blocks(page.read_text(encoding="utf-8")) if line not in marked]
    assert not unmarked, f"{page.relative_to(REPO)}: bash blocks at lines {unmarked} neither a recipe nor unchecked=WHY"


def test_a_recipe_is_a_marked_bash_block_with_its_claims(tmp_path: Path) -> None:
    checker = recipe_checker()
    page = checker.REPO / "docs" / "page.md"  # a page of the docs, as the checker names pages by their place
    text = ('<!-- recipe: seconds=90 outcome="success: (9[5-9]|100)%" -->\n```bash\npivotctl train\n```\n'
            "```bash\npivotctl info\n```\n<!-- recipe: quick exit=1 outcome=x -->\n```bash\na\nb\n```\n")
    found = list(checker.recipes_in(page, text))
    assert [(r.line, r.script, r.seconds, r.outcome, r.exit, r.quick) for r in found] == [
        (2, "pivotctl train", 90.0, "success: (9[5-9]|100)%", 0, False), (9, "a\nb", None, "x", 1, True)]
    with pytest.raises(ValueError, match="unknown recipe key"):
        list(checker.recipes_in(page, "<!-- recipe: minutes=3 -->\n```bash\nx\n```\n"))
    with pytest.raises(ValueError, match="unknown recipe key"):
        list(checker.recipes_in(page, '<!-- recipe: unchecked="" -->\n```bash\nx\n```\n'))  # a reason is given
    with pytest.raises(ValueError, match="no other claim"):
        list(checker.recipes_in(page, '<!-- recipe: unchecked="a real cell" seconds=3 -->\n```bash\nx\n```\n'))
    with pytest.raises(ValueError, match="give seconds=N too"):
        list(checker.recipes_in(page, "<!-- recipe: speed=7000 -->\n```bash\nx\n```\n"))
    [timed] = checker.recipes_in(page, '<!-- recipe: seconds=300 speed=7000 outcome=x -->\n```bash\nx\n```\n')
    assert (timed.seconds, timed.speed) == (300.0, 7000.0)
    [aside] = checker.recipes_in(page, '<!-- recipe: unchecked="needs a display" -->\n```bash\nrerun a.rrd\n```\n')
    assert (aside.unchecked, aside.line, checker.bash_blocks(text)) == ("needs a display", 2, [2, 5, 9])
    shown = '```text\n<!-- recipe: quick outcome=x -->\n```\n```bash\nx\n```\n'
    assert list(checker.recipes_in(page, shown)) == []  # a comment shown inside a block marks nothing
    with pytest.raises(ValueError, match="docs/page.md:1: a recipe comment must stand just before the fence of a block"):
        list(checker.recipes_in(page, "<!-- recipe: quick -->\ntext\n"))
    with pytest.raises(ValueError, match="just before the fence of a block of commands"):
        list(checker.recipes_in(page, "<!-- recipe: quick -->\n```text\nx\n```\n"))
    [sh, long] = checker.recipes_in(page, '<!-- recipe: unchecked="a real cell" -->\n```sh\nssh cell\n```\n'
                                          "<!-- recipe: quick -->\n````bash title\necho '```'\n```\nls\n````\n")
    assert (sh.unchecked, long.script) == ("a real cell", "echo '```'\n```\nls")  # closed as CommonMark closes it


def test_a_recipe_fails_on_its_exit_its_outcome_or_its_time(tmp_path: Path) -> None:
    checker = recipe_checker()
    page = checker.REPO / "docs" / "page.md"
    holds, wrong_exit, wrong_outcome, too_slow = (
        checker.Recipe(page, 1, "echo 'success: 97%'", seconds=None, outcome=r"success: 9\d%"),
        checker.Recipe(page, 1, "exit 3", outcome="."),
        checker.Recipe(page, 1, "echo 'success: 40%'", outcome=r"success: 9\d%"),
        checker.Recipe(page, 1, "sleep 0.5; echo ok", seconds=0.1, outcome="ok"))
    outcomes = [checker.run(recipe, tmp_path) for recipe in (holds, wrong_exit, wrong_outcome, too_slow)]
    assert [o.held for o in outcomes] == [True, False, False, False]
    assert (outcomes[1].exit_held, outcomes[2].outcome_held, outcomes[3].time_held) == (False, False, False)
    assert outcomes[0].matched == "success: 97%"


def test_a_recipe_that_gives_its_speed_is_held_to_its_time_at_the_speed_now(tmp_path: Path) -> None:
    """A machine at a fifth of the speed the time was measured at takes five times as long, and that holds."""
    checker = recipe_checker()
    recipe = checker.Recipe(checker.REPO / "docs" / "page.md", 1, "sleep 0.5; echo ok", seconds=0.1, speed=1000.0,
                            outcome="ok")
    assert checker.expected_seconds(recipe, 500.0) == 0.2 and checker.expected_seconds(recipe, None) == 0.1
    slow = checker.run(recipe, tmp_path, speed=lambda: 200.0)
    assert slow.held and slow.speed == 200.0 and slow.expected_seconds == pytest.approx(0.5)
    assert not checker.run(recipe, tmp_path, speed=lambda: 1000.0).time_held  # at its own speed, 0.5 s is too slow
    untimed = checker.run(checker.Recipe(recipe.page, 1, "echo ok", outcome="ok"), tmp_path, speed=lambda: 1 / 0)
    assert untimed.held and untimed.speed is None  # only a timed recipe measures the speed


def test_what_a_recipe_leaves_running_is_stopped_and_its_exit_seen_at_once(tmp_path: Path) -> None:
    """A block that fails with a job in the background ends when its shell does, and the job with it."""
    checker = recipe_checker()
    page = checker.REPO / "docs" / "page.md"
    started = time.monotonic()
    outcome = checker.run(checker.Recipe(page, 1, "sleep 300 & echo $! > job; false", exit=1), tmp_path)
    assert outcome.held and outcome.status == 1 and time.monotonic() - started < 30
    job = int((tmp_path / "job").read_text())
    with pytest.raises(ProcessLookupError):
        os.kill(job, 0)


def test_a_failing_speed_probe_leaves_the_time_unscaled(tmp_path: Path) -> None:
    checker = recipe_checker()
    recipe = checker.Recipe(checker.REPO / "docs" / "page.md", 1, "echo ok", seconds=60, speed=1000.0, outcome="ok")

    def broken() -> float:
        raise ValueError("exit 1: no env")

    outcome = checker.run(recipe, tmp_path, speed=broken)
    assert outcome.speed is None and outcome.expected_seconds == 60 and not outcome.time_held  # 0 s is not 60 s

    def hung() -> float:
        raise subprocess.TimeoutExpired("probe", 120)

    assert checker.run(recipe, tmp_path, speed=hung).speed is None


def test_a_recipe_comment_with_a_bad_value_is_refused_with_its_place() -> None:
    checker = recipe_checker()
    page = checker.REPO / "docs" / "page.md"
    for keys, message in (("seconds=abc", "seconds must be a positive number"), ("seconds=0", "positive number"),
                          ("seconds=nan", "positive number"), ("seconds=9 speed=-1", "speed must be a positive"),
                          ("exit=1.5", "exit must be an exit status"), ('outcome="("', "not a regular expression"),
                          ('outcome="unclosed', "No closing quotation"), ("quick quick", "given twice")):
        with pytest.raises(ValueError, match=f"docs/page.md:1: .*{re.escape(message)}"):
            list(checker.recipes_in(page, f"<!-- recipe: {keys} -->\n```bash\nx\n```\n"))
    with pytest.raises(ValueError, match="docs/page.md:2: a recipe's block is empty"):
        list(checker.recipes_in(page, "<!-- recipe: quick -->\n```bash\n```\n"))


def test_fences_are_read_as_commonmark_reads_them() -> None:
    """A fence with a language inside a block is its content; a block of shell commands counts whatever its name."""
    checker = recipe_checker()
    text = "````text\n```bash\nshown\n```\n````\n```sh\nls\n```\n```text\n```bash\n```\n```console\nx\n```\n"
    assert checker.bash_blocks(text) == [6, 12]


@pytest.mark.slow
@pytest.mark.parametrize("recipe", QUICK, ids=lambda r: r.where)
def test_quick_recipe_runs_as_written(recipe: Any, tmp_path: Path) -> None:
    """Its exit status and outcome; its time is the recipe check's (``python docs/check_recipes.py``)."""
    outcome = recipe_checker().run(recipe, recipe_checker().scratch(tmp_path))
    assert outcome.exit_held and outcome.outcome_held, f"{recipe.where}: exit {outcome.status}\n{outcome.tail}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["examples"], f"{recipe.where}: wrote into the working directory"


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
