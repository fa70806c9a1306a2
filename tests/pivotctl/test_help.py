"""Every command's ``--help`` as a newcomer reads it in an 80-column terminal.

No line is wider than the terminal (click wraps the prose; the examples are printed as written, so each
must fit); every example parses against the CLI and names only files the repository ships (output paths
aside); every path the prose points to exists; the list of commands gives each one's summary whole, on
one line; and nothing of the source's markup shows: no double backticks, no ``{policy}`` placeholders,
no Python types such as ``<list[Path]>``.
"""

from __future__ import annotations

import importlib.util
import inspect
import os
import re
import shlex
import subprocess
import sys
import tomllib
from dataclasses import fields
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import typer.main

from pivotctl.cli import app
from pivotctl.scene import Contact, Gripper, load_scene

REPO = Path(__file__).resolve().parents[2]
WIDTH = 80
SHIPPED = (".toml", ".zip", ".onnx", ".json")
"""An argument with one of these endings, or under examples/, names a file the repository must ship."""
OUTPUTS = ("--out", "--record")
"""Options whose value is a path the command writes: it need not exist."""
END = "--- end of help ---"


def cli_parse() -> ModuleType:
    """tests/cli_parse.py, loaded from its file (``tests`` is no package)."""
    spec = importlib.util.spec_from_file_location("cli_parse", REPO / "tests" / "cli_parse.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def commands() -> dict[tuple[str, ...], Any]:
    """Every command and group of the app, by the words that name it after ``pivotctl`` (``()`` for the
    app itself), with its click command."""
    found, stack = {}, [((), typer.main.get_command(app))]
    while stack:
        words, command = stack.pop()
        found[words] = command
        for sub in getattr(command, "list_commands", lambda _: [])(None):
            stack.append(((*words, sub), command.get_command(None, sub)))
    return found


COMMANDS = commands()
GROUPS = [words for words, command in COMMANDS.items() if hasattr(command, "list_commands")]
LEAVES = [words for words in COMMANDS if words not in GROUPS]


def name(words: tuple[str, ...]) -> str:
    return " ".join(("pivotctl", *words))


@pytest.fixture(scope="module")
def helps() -> dict[tuple[str, ...], str]:
    """Every command's ``--help`` as printed in a terminal of WIDTH columns: click reads COLUMNS, in a
    fresh process (CliRunner would fix the width at 80, where a terminal of 80 columns gets 78)."""
    code = f"""
from pivotctl.cli import app
for words in {[list(words) for words in COMMANDS]!r}:
    try:
        app([*words, "--help"], prog_name="pivotctl", standalone_mode=False)
    except SystemExit:
        pass
    print({END!r})
"""
    printed = subprocess.run([sys.executable, "-c", code], env=os.environ | {"COLUMNS": str(WIDTH)}, cwd=REPO,
                             capture_output=True, text=True, check=True, timeout=120).stdout
    texts = printed.split(END + "\n")
    assert len(texts) == len(COMMANDS) + 1 and texts[-1] == "", printed
    return dict(zip(COMMANDS, texts, strict=False))


def examples(text: str) -> list[str]:
    """The command lines of a help's Examples block, as printed."""
    block = text.split("\n  Examples:\n", 1)[1]
    section = re.split(r"\n(?=\S)", block, maxsplit=1)[0]  # up to the next heading (Arguments:, Options:)
    return [line.strip() for line in section.splitlines() if line.strip()]


def summary(command: Any) -> str:
    """The first paragraph of a command's help text, on one line."""
    return " ".join(inspect.cleandoc(command.help).split("\n\n")[0].split())


@pytest.mark.parametrize("words", COMMANDS, ids=name)
def test_no_line_of_a_help_is_wider_than_the_terminal(words: tuple[str, ...], helps: dict) -> None:
    wide = [line for line in helps[words].splitlines() if len(line) > WIDTH]
    assert wide == []


@pytest.mark.parametrize("words", LEAVES, ids=name)
def test_every_example_is_one_line_of_the_command_that_parses_and_names_shipped_files(
        words: tuple[str, ...], helps: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(REPO)  # a reader runs the examples from the repository's root
    lines = examples(helps[words])
    assert lines and all(line.startswith("pivotctl ") for line in lines), "one command line each, no continuation"
    assert any(shlex.split(line)[:len(words) + 1] == ["pivotctl", *words] for line in lines)
    parse = cli_parse().parse
    for line in lines:
        argv = tuple(shlex.split(line))
        try:
            parse(argv)
        except Exception as exc:  # click's errors come from typer's vendored copy: matched by what they carry
            pytest.fail(f"{line}: does not parse: {exc.format_message() if hasattr(exc, 'format_message') else exc!r}")
        named = [word for before, word in zip(("", *argv), argv, strict=False) if before not in OUTPUTS]
        missing = [word for word in named if (word.endswith(SHIPPED) or word.startswith("examples/"))
                   and not (REPO / word).exists()]
        assert missing == [], f"{line}: names files the repository does not ship"


@pytest.mark.parametrize("words", COMMANDS, ids=name)
def test_every_path_the_help_points_to_exists(words: tuple[str, ...], helps: dict) -> None:
    pointed = {found.rstrip(".,;:)") for found in re.findall(r"(?<![\w/])(?:docs|examples)/[\w./-]+", helps[words])}
    assert [path for path in sorted(pointed) if not (REPO / path).exists()] == []


def test_the_robot_options_point_to_the_page_that_documents_the_robot_file() -> None:
    pages = set()
    for command in COMMANDS.values():
        for param in getattr(command, "params", []):
            if "--robot" in getattr(param, "opts", ()):
                pages.update(re.findall(r"docs/[\w./-]+\.md", param.help))
    assert pages, "a --robot option says where the robot file is documented"
    assert all("--robot FILE" in (REPO / page).read_text(encoding="utf-8") for page in pages)


@pytest.mark.parametrize("words", GROUPS, ids=name)
def test_the_list_of_commands_gives_each_summary_whole_on_one_line(words: tuple[str, ...], helps: dict) -> None:
    listed = helps[words].split("\nCommands:\n", 1)[1].splitlines()
    group = COMMANDS[words]
    for sub in group.list_commands(None):
        rows = [line.split(None, 1)[1] for line in listed if line.split(None, 1)[0] == sub]
        assert rows == [summary(group.get_command(None, sub))], f"{name((*words, sub))} is listed as {rows}"


@pytest.mark.parametrize("words", COMMANDS, ids=name)
def test_no_markup_shows_in_a_help(words: tuple[str, ...], helps: dict) -> None:
    text = helps[words]
    assert "``" not in text
    assert re.findall(r"\{[^}]*\}", text) == [], "a placeholder left to fill ({policy}) or a literal brace"
    types = re.findall(r"<([^>]*)>", text)
    assert [shown for shown in types if not re.fullmatch(r"[a-z]+", shown)] == [], "a metavar is one word: <path>"


def test_a_required_argument_and_an_optional_one_read_as_click_writes_them(helps: dict) -> None:
    assert helps[("deploy",)].startswith("Usage: pivotctl deploy [OPTIONS] POLICY\n")
    assert helps[("rollout",)].startswith("Usage: pivotctl rollout [OPTIONS] [POLICY]\n")
    assert helps[("plot",)].startswith("Usage: pivotctl plot [OPTIONS] SOURCE...\n")
    assert re.search(r"^  SOURCE\.\.\.  Run folders", helps[("plot",)], flags=re.M)


def test_the_nominal_scene_states_the_built_in_contact_and_gripper() -> None:
    path = REPO / "examples" / "nominal.toml"
    tables = tomllib.loads(path.read_text(encoding="utf-8"))
    assert set(tables) == {"contact", "gripper"}
    assert set(tables["contact"]) == {f.name for f in fields(Contact)}
    assert set(tables["gripper"]) == {f.name for f in fields(Gripper)}
    assert load_scene(path) == load_scene()
