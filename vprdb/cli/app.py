"""The `vprdb` app, its console and what every command shares: arguments, errors, progress."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from ..config import QuerySettings, SequenceSettings
from ..errors import VprdbError

app = typer.Typer(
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

err = Console(stderr=True)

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
    int, typer.Option(help="Sequence filter: places per frame the stream may move, either way.")
]
JumpOpt = Annotated[
    float, typer.Option(help="Sequence filter: belief spread uniformly each frame (re-localization).")
]
EstimatorOpt = Annotated[
    str | None,
    typer.Option(
        help="mnn-ransac's homography estimator: ransac (the paper's, default) or usac_accurate "
        "(~20x faster verification; -3 R@1 on GardensPoint's hardest pair)."
    ),
]
ScoringOpt = Annotated[
    str,
    typer.Option(
        help="How the verified candidates are ranked: fused (global and local evidence, weighed by the "
        "map's own calibration) or paper (HEAPUtil's inliers / (query + candidate keypoints))."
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


def fail(message: str, code: int = 1) -> None:
    err.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn a VprdbError into one line on stderr and a non-zero exit; never a traceback."""
    try:
        yield
    except VprdbError as exc:
        fail(str(exc))
    except KeyboardInterrupt:
        err.print("interrupted")
        raise typer.Exit(130) from None


def progress_bar() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(),
        console=err,
        transient=False,
    )


def emit(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()
