"""The `vprdb` app, its console and what every command shares: arguments, errors, progress."""

from __future__ import annotations

import errno
import json
import logging
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn
from rich.text import Text
from typer.core import TyperGroup

from ..config import QuerySettings, SequenceSettings
from ..errors import VprdbError
from .interrupts import on_ctrl_c

# Characters that would act on the terminal instead of showing (ESC sequences, carriage returns, bidi
# overrides that reorder what follows, line breaks inside a one-line message) and lone surrogates, which
# stand for bytes of a file name that are not UTF-8.
_INVISIBLE = re.compile(
    "[\x00-\x1f\x7f-\x9f\u061c\u200e\u200f\u2028\u2029\u202a-\u202e\u2066-\u2069\ud800-\udfff]"
)


def _code(char: str) -> str:
    o = ord(char)
    if 0xDC80 <= o <= 0xDCFF:  # surrogateescape: the byte it stands for
        return f"\\x{o - 0xDC00:02x}"
    return f"\\x{o:02x}" if o < 0x100 else f"\\u{o:04x}"


def visible(text: object, keep: str = "") -> str:
    """`text` with every control character shown as an escape (\\x1b), except those in `keep`."""
    return _INVISIBLE.sub(lambda m: m.group() if m.group() in keep else _code(m.group()), str(text))


class Terminal(Console):
    """The console of every message: no markup, no emoji codes, control characters made visible.

    File names, traverse names and options are printed as given; with markup on, `[/x]` in one of them
    would raise and `[red]x.jpg` would print as `x.jpg`. Styles come from `styled` instead.
    """

    def __init__(self, **kw: Any) -> None:
        super().__init__(markup=False, emoji=False, **kw)

    def render_str(self, text: str, **kw: Any) -> Text:
        return super().render_str(visible(text, keep="\n\t\r"), **{**kw, "markup": False, "emoji": False})


def styled(label: str, style: str, rest: object) -> Text:
    """A message line: `label` in `style`, then `rest` shown as it is (on one line)."""
    return Text.assemble((label, style), " ", visible(rest))


class VprdbGroup(TyperGroup):
    """The top-level command: whatever goes wrong ends as one line on stderr and an exit code of
    0 (done), 1 (an error), 2 (a command line that does not parse) or 130 (interrupted)."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        threading.excepthook = _thread_failed
        sys.unraisablehook = _unraisable
        root = logging.getLogger()
        if not any(isinstance(h, _LibraryLog) for h in root.handlers):
            root.addHandler(_LibraryLog(logging.WARNING))
        if threading.current_thread() is threading.main_thread():
            on_ctrl_c(signal.default_int_handler)  # Ctrl-C is KeyboardInterrupt again
        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except (typer.Abort, KeyboardInterrupt):
            code = _say("interrupted", 130)
        except Exception as exc:  # the last line of defence: never a traceback
            code = _failed(exc)
        if threading.current_thread() is threading.main_thread():
            # The command is over and its exit code decided. Python's shutdown resets a handled SIGINT to
            # the default action, and a Ctrl-C landing in the native libraries' teardown killed the
            # process (-SIGINT) or crashed it (SIGSEGV); ignored, it changes nothing.
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        sys.exit(code if isinstance(code, int) else 0)


def _say(line: str, code: int) -> int:
    with suppress(OSError):  # stderr may be gone too
        err.print(visible(line), soft_wrap=True, highlight=False)
    return code


def _failed(exc: BaseException) -> int:
    from typer._click.exceptions import ClickException, NoArgsIsHelpError

    if isinstance(exc, NoArgsIsHelpError):
        return exc.exit_code  # the help was printed
    if isinstance(exc, ClickException):
        ctx = getattr(exc, "ctx", None)
        hint = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
        return _say(f"error: {exc.format_message()}{hint}", exc.exit_code)
    if isinstance(exc, OSError) and exc.errno == errno.EPIPE:
        return stdout_gone()
    if isinstance(exc, RuntimeError) and str(exc) == "Query interrupted":  # DuckDB's word for Ctrl-C
        return _say("interrupted", 130)
    return _say(f"error: internal error ({_named(exc)}); please report it", 1)


def _named(exc: BaseException | None, kind: type | None = None) -> str:
    """`Type: first line of the message`, for one-line reports of an exception."""
    reason = (str(exc).strip().splitlines() or [""])[0]
    return f"{(kind or type(exc)).__name__}: {reason}"


def stdout_gone() -> int:
    """The reader of stdout went away (`vprdb query ... | head -1`): stop quietly, exit 1.

    What is still buffered for it goes to /dev/null, so the interpreter's last flush raises nothing."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
    return 1


class _LibraryLog(logging.Handler):
    """A library's own warning or error (SQLAlchemy's pool closing a connection, ...) as one line on
    stderr, never the traceback it carries. One caused by Ctrl-C is dropped: the command says
    `interrupted` itself once the interrupt reaches it."""

    def emit(self, record: logging.LogRecord) -> None:
        exc = record.exc_info[1] if record.exc_info else None
        if exc is not None and not isinstance(exc, Exception):
            return
        try:
            line = record.getMessage()
        except Exception:  # a record whose arguments do not fit its format
            line = str(record.msg)
        if exc is not None:
            line += f" ({_named(exc)})"
        _say(f"warning: {line}", 0)


def _unraisable(args: sys.UnraisableHookArgs) -> None:
    """An exception Python could not raise (in a finaliser, say) as one line instead of its
    traceback; one caused by Ctrl-C is dropped, as for library logs."""
    if args.exc_value is None or isinstance(args.exc_value, Exception):
        _say(f"warning: ignored in {args.object!r} ({_named(args.exc_value, args.exc_type)})", 0)


def _thread_failed(args: threading.ExceptHookArgs) -> None:
    if args.exc_type is not SystemExit:
        _say(f"error: internal error in a background thread ({_named(args.exc_value, args.exc_type)})", 1)


app = typer.Typer(
    cls=VprdbGroup,
    name="vprdb",
    help="A streaming map database for visual place recognition (HEAPUtil: utility-filtered matching).\n\n"
    "Typical use: `vprdb ingest city.vprdb day/ --traverse day --frame-positions`, then "
    "`vprdb query city.vprdb night/` (one JSON line per frame), `vprdb eval ...` for recall, "
    "`vprdb serve city.vprdb` to look inside. `vprdb demo` runs all of it on a synthetic street.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="markdown",  # docstring paragraphs reflow to the terminal instead of breaking twice
)
db_app = typer.Typer(help="Schema maintenance: upgrade a map made by an older vprdb.", no_args_is_help=True)
app.add_typer(db_app, name="db")

err = Terminal(stderr=True)

MapArg = Annotated[
    str,
    typer.Argument(
        help="Map: a DuckDB file path (e.g. maps/city.vprdb) or an SQLAlchemy URL "
        "(postgresql+psycopg://user@host/db)."
    ),
]
SourceArg = Annotated[
    str,
    typer.Argument(
        help="Frames: a folder, a glob ('imgs/*.jpg'), a video, a CSV manifest "
        "(path[,x,y|lat,lon][,timestamp]), a HEAPUtil .mat, or '-' for "
        "image paths on stdin."
    ),
]

SEQ_DEFAULTS = SequenceSettings()
QUERY_DEFAULTS = QuerySettings()
MaxSpeedOpt = Annotated[
    int,
    typer.Option(
        help="Sequence filter: places per frame the stream may move, either way, at first; a track that "
        "keeps running at that speed doubles it once."
    ),
]
JumpOpt = Annotated[
    float, typer.Option(help="Sequence filter: belief spread uniformly each frame (re-localization).")
]
EstimatorOpt = Annotated[
    str | None,
    typer.Option(
        help="mnn-ransac's geometric verifier: fundamental (the default: a fundamental matrix by "
        "MAGSAC++: 5-10x faster verification than RANSAC, 1.5-2.5 R@1 better on GardensPoint's held-out "
        "pair), "
        "ransac (the paper's homography; with --scoring paper it reproduces the paper's Table I), "
        "usac_accurate, usac_magsac or usac_default (fast homographies)."
    ),
]
ScoringOpt = Annotated[
    str,
    typer.Option(
        help="How the verified candidates are ranked: fused (global and local evidence, weighed by the "
        "map's own calibration) or paper (HEAPUtil's inliers / (query + candidate keypoints))."
    ),
]
SoftPowerOpt = Annotated[
    float,
    typer.Option(
        help="Soft modes (ps-soft, es+ps-soft): each inlier counts by its reference keypoint's cluster PS "
        "utility to this power, scaled to mean 1 over the place's keypoints (0: every inlier counts 1)."
    ),
]
FormatOpt = typer.Option(
    "--format",
    help="Dataset layout: auto (detected), plain, vpr-methods (VPR-methods-evaluation: positions in "
    "@east@north@...@.jpg file names) or vpr-bench (ref/, query/, ground_truth_new.npy).",
)
TrustOpt = Annotated[
    float, typer.Option(help="Sequence filter: belief mass above which the sequence answer is trusted.")
]
VerifyAllOpt = Annotated[
    bool,
    typer.Option(
        "--verify-all",
        help="Verify every candidate of every frame. By default a single frame stops once a candidate "
        "verifies far above chance (after the first 10 by retrieval; about 13 of 20 on GardensPoint), and "
        "with --sequence a trusted track verifies only the candidates near it and the first few by "
        "retrieval, about half as many.",
    ),
]


def fail(message: str, code: int = 1) -> None:
    err.print(styled("error:", "bold red", message), highlight=False, soft_wrap=True)
    raise typer.Exit(code)


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn a VprdbError, or a file the system refused, into one line on stderr and a non-zero exit;
    never a traceback."""
    try:
        yield
    except VprdbError as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        err.print("interrupted")
        raise typer.Exit(130) from None
    except BrokenPipeError:
        raise typer.Exit(stdout_gone()) from None
    except OSError as exc:
        if exc.filename is None:
            raise
        # a file the run was writing or reading when the system refused it (full disk, a path through a
        # file, no permission): the file and the reason, as for every other bad input
        fail(f"{exc.filename}: {exc.strerror or exc}")


def check_port(port: int, option: str = "--port") -> None:
    """Before anything is loaded: a port a socket can have (viser hung on 70000 or -1)."""
    if not 0 <= port <= 65535:
        raise VprdbError(f"{option} {port}: a port is 1..65535, or 0 for any free one")


def check_new_file(path: Path | None, force: bool, option: str) -> None:
    """An output file can be written where it is named and is not overwritten unless asked to (--force);
    checked before the work starts, so that a long run does not fail at its end."""
    if path is None:
        return
    if path.is_dir():
        raise VprdbError(f"{option} {path}: is a folder; give a file name")
    if path.exists() and not force:
        raise VprdbError(f"{option} {path} already exists; add --force to overwrite it")
    _check_writable_folder(path.parent, option, path, create=False)


def check_new_folder(path: Path, option: str) -> None:
    """An output folder is one, or can be made (its nearest existing parent is a writable folder)."""
    if path.exists() and not path.is_dir():
        raise VprdbError(f"{option} {path}: is a file; give a folder")
    _check_writable_folder(path, option, path, create=True)


def _check_writable_folder(folder: Path, option: str, named: Path, create: bool) -> None:
    existing = folder
    while create and not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if existing.exists() and not existing.is_dir():
        raise VprdbError(f"{option} {named}: {existing} is a file, not a folder")
    if not existing.exists():
        raise VprdbError(f"{option} {named}: the folder {folder} does not exist")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise VprdbError(f"{option} {named}: cannot write in {existing}")


LOGGED_EVERY_S = 30.0  # how often a bar whose stderr is no terminal (a log file, CI) writes a line


class _ShownWithItsFirstTask(Progress):
    """A progress display that starts with its first task: a command that fails before any (a bad
    argument, a map that cannot be read) prints its one-line error and no blank line of an empty bar.

    On a stderr that is no terminal the bar is drawn once, at the end; so that a log shows a long run
    moving, each task also writes a plain line of its state every `LOGGED_EVERY_S`."""

    def __init__(self, *columns: Any, **kwargs: Any) -> None:
        super().__init__(*columns, **kwargs)
        self._logged_at: dict[TaskID, float] = {}

    def __enter__(self) -> _ShownWithItsFirstTask:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.live.is_started:
            self.stop()

    def add_task(self, *args: Any, **kwargs: Any) -> TaskID:
        if not self.live.is_started:
            self.start()
        task = super().add_task(*args, **kwargs)
        self._logged_at[task] = time.monotonic()
        return task

    def update(self, task_id: TaskID, **kwargs: Any) -> None:
        super().update(task_id, **kwargs)
        if self.console.is_terminal:
            return
        now = time.monotonic()
        if now - self._logged_at.get(task_id, now) >= LOGGED_EVERY_S:
            self._logged_at[task_id] = now
            task = self._tasks[task_id]
            total = "?" if task.total is None else f"{task.total:.0f}"
            elapsed = int(task.elapsed or 0)
            rate = task.fields.get("rate", "")
            line = (
                f"{task.description} {task.completed:.0f}/{total} {rate} {elapsed // 60}:{elapsed % 60:02d}"
            )
            self.console.print(" ".join(line.split()), highlight=False)


def progress_bar() -> Progress:
    return _ShownWithItsFirstTask(
        TextColumn("{task.description}", style="bold", markup=False),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}", markup=False),
        TimeElapsedColumn(),
        console=err,
        transient=False,
    )


def emit(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()
