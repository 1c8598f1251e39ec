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


def test_a_bar_on_a_stderr_that_is_no_terminal_writes_a_line_of_its_state_now_and_then(monkeypatch):
    """A log file (CI, nohup) gets no live bar, only its last state: a long run writes lines as it goes."""
    import importlib
    import io

    cli = importlib.import_module("vprdb.cli.app")
    log = io.StringIO()
    monkeypatch.setattr(cli, "err", cli.Terminal(file=log, width=100))
    monkeypatch.setattr(cli, "LOGGED_EVERY_S", 0.0)
    with cli.progress_bar() as bar:
        task = bar.add_task("eval", total=None, rate="")
        for n in (1, 2, 3):
            bar.update(task, completed=n, total=3, rate=f"{n}.0 frames/s")
    lines = log.getvalue().splitlines()
    assert lines[:3] == [f"eval {n}/3 {n}.0 frames/s 0:00" for n in (1, 2, 3)]
    assert "3/3" in lines[-1]  # and the bar as it ended
    monkeypatch.setattr(cli, "LOGGED_EVERY_S", 3600.0)
    quiet = io.StringIO()
    monkeypatch.setattr(cli, "err", cli.Terminal(file=quiet, width=100))
    with cli.progress_bar() as bar:
        task = bar.add_task("eval", total=3, rate="")
        bar.update(task, completed=1)
    assert len(quiet.getvalue().splitlines()) == 1  # a short run: the last state alone
