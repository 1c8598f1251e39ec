"""`--help` shows every option's help as written: the app renders help as markdown, where a pair of
`*` or `_` in plain text would turn into emphasis and eat the characters a user needs to type."""

from __future__ import annotations

import re

import typer
from typer.testing import CliRunner

from vprdb.cli import app

BOX = re.compile(r"[│╭╮╰╯─]")


def commands(group, path=()):
    for name, command in group.commands.items():
        if hasattr(command, "commands"):
            yield from commands(command, (*path, name))
        else:
            yield (*path, name), command


def flat(text: str) -> str:
    """Text without the help panel's frame, backticks (code spans) and line breaks."""
    return " ".join(BOX.sub(" ", text).replace("`", "").split())


def test_every_option_help_is_shown_verbatim():
    listed = list(commands(typer.main.get_command(app)))
    assert {("query",), ("eval",), ("ingest",), ("db", "upgrade")} <= {path for path, _ in listed}
    mangled = []
    for path, command in listed:
        result = CliRunner().invoke(app, [*path, "--help"], env={"COLUMNS": "100"}, terminal_width=100)
        assert result.exit_code == 0, (path, result.output)
        shown = flat(result.output)
        for param in command.params:
            written = getattr(param, "help", None)
            if written and flat(written) not in shown:
                mangled.append((" ".join(path), param.name, written))
    assert not mangled, mangled
