"""The `vprdb` command line: each command parses, calls one function, prints.

Human output (rich) goes to stderr; machine output (JSON lines) to stdout, so `vprdb query ... | jq` works.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from .config import (
    SELECTION_MODES,
    TABLE_MODES,
    UTILITY_MODES,
    QuerySettings,
    SequenceSettings,
    map_settings,
    parse_clusters,
)
from .errors import VprdbError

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

_SEQ = SequenceSettings()
_QUERY = QuerySettings()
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
TrustOpt = Annotated[
    float, typer.Option(help="Sequence filter: belief mass above which the sequence answer is trusted.")
]


def _fail(message: str, code: int = 1) -> None:
    err.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


@contextmanager
def _user_errors() -> Iterator[None]:
    """Turn a VprdbError into one line on stderr and a non-zero exit; never a traceback."""
    try:
        yield
    except VprdbError as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        err.print("interrupted")
        raise typer.Exit(130) from None


def _progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(),
        console=err,
        transient=False,
    )


def _emit(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


# ------------------------------------------------------------------------------------------------ init


@app.command()
def init(
    map: MapArg,
    preset: Annotated[str, typer.Option(help="Named settings: default, fast, accurate, paper.")] = "default",
    encoder: Annotated[str | None, typer.Option(help="Global encoder (see `vprdb models`).")] = None,
    encoder_weights: Annotated[str | None, typer.Option(help="Checkpoint for netvlad-vgg16.")] = None,
    clusters: Annotated[int | None, typer.Option(help="VLAD clusters K: 8, 16, 32, 64 or 128.")] = None,
    extractor: Annotated[str | None, typer.Option(help="Local feature extractor.")] = None,
    extractor_weights: Annotated[str | None, typer.Option(help="Weights file for superpoint.")] = None,
    max_keypoints: Annotated[int | None, typer.Option(help="Keypoints kept per image.")] = None,
    matcher: Annotated[str | None, typer.Option(help="Default matcher of the map.")] = None,
    position_kind: Annotated[
        str | None, typer.Option(help="'frames' (sequence index) or 'metres' (GPS/UTM).")
    ] = None,
    radius: Annotated[
        float | None, typer.Option(help="Positive radius P (frames or metres); negatives lie beyond 2P.")
    ] = None,
    utility_distance: Annotated[
        str | None, typer.Option(help="'official' (final VLAD slices) or 'raw' (residual sums).")
    ] = None,
) -> None:
    """Create an empty map with its settings fixed (they are stored in the map)."""
    from .store import MapStore

    with _user_errors():
        settings = map_settings(
            preset,
            encoder=encoder,
            encoder_weights=encoder_weights,
            num_clusters=clusters,
            extractor=extractor,
            extractor_weights=extractor_weights,
            max_keypoints=max_keypoints,
            matcher=matcher,
            position_kind=position_kind,
            positive_radius=radius,
            utility_distance=utility_distance,
        )
        MapStore.create(map, settings).close()
    err.print(
        f"created map [bold]{map}[/] ({settings.encoder} K={settings.num_clusters}, {settings.extractor}, "
        f"P={settings.positive_radius:g} {settings.position_kind})"
    )


# ---------------------------------------------------------------------------------------------- ingest


@app.command()
def ingest(
    map: MapArg,
    source: SourceArg,
    traverse: Annotated[str, typer.Option(help="Name of this traverse in the map (e.g. 'day-2024-05').")],
    conditions: Annotated[str, typer.Option(help="Free note: weather, time of day, camera.")] = "",
    positions: Annotated[
        Path | None, typer.Option(help="CSV joining positions (x,y or lat,lon) to file names.")
    ] = None,
    frame_positions: Annotated[
        bool,
        typer.Option("--frame-positions", help="Use the frame index as position (datasets without GPS)."),
    ] = False,
    every: Annotated[int, typer.Option(help="Keep every N-th frame.")] = 1,
    strict: Annotated[bool, typer.Option(help="Stop at the first bad frame instead of skipping it.")] = False,
    allow_outside: Annotated[
        bool, typer.Option(help="Let manifest paths leave the manifest's folder.")
    ] = False,
    mat_part: Annotated[str, typer.Option(help="For a .mat source: 'db' or 'query' images.")] = "db",
    batch_size: Annotated[int, typer.Option(help="Places per transaction.")] = 8,
) -> None:
    """Add a traverse to a map; creates the map with default settings if it does not exist.

    Re-running the same ingest is idempotent (frames are identified by sha256) and resumes a killed run.
    """
    from .pipeline import Ingestor
    from .sources import open_source

    with _user_errors():
        frames = open_source(  # checks the source before a map is created for it
            source, every=every, positions=positions, allow_outside=allow_outside, mat_part=mat_part
        )
        metric_source = positions is not None or Path(source).suffix.lower() in (".csv", ".mat")
        store = _open_or_create(map, "frames" if frame_positions else ("metres" if metric_source else None))
        with store, _progress() as bar:
            if frame_positions and store.settings.position_kind != "frames":
                raise VprdbError(f"{map}: this map uses metric positions; drop --frame-positions")
            task = bar.add_task(f"ingest {traverse}", total=None, rate="")

            def on_event(kind: str, payload: dict) -> None:
                if kind == "bad":
                    bar.console.print(
                        f"[yellow]skipped[/] {payload['error']}", highlight=False, soft_wrap=True
                    )
                elif kind == "vocabulary":
                    bar.console.print(
                        f"fitted the map's vocabulary: K={payload['clusters']} on {payload['frames']} frames"
                    )
                elif kind == "batch":
                    elapsed = bar.tasks[task].elapsed or 1e-9
                    bar.update(
                        task, completed=payload["ingested"], rate=f"{payload['ingested'] / elapsed:.2f} img/s"
                    )

            report = Ingestor(store, batch_size=batch_size, strict=strict, events=on_event).run(
                frames, traverse, conditions
            )
    err.print(
        f"ingested {report.ingested}, skipped {report.bad}, duplicates {report.duplicates} "
        f"in {report.seconds:.1f} s ({report.rate:.2f} img/s)"
    )


def _open_or_create(map: str, position_kind: str | None):
    from .store import MapStore

    if "://" not in map and not Path(map).exists():
        settings = map_settings(position_kind=position_kind or "frames")
        err.print(
            f"creating map [bold]{map}[/] with default settings ({settings.position_kind} positions; "
            "see `vprdb init --help` to choose)"
        )
        return MapStore.create(map, settings)
    return MapStore.open(map)


# ------------------------------------------------------------------------------------------------ info


@app.command()
def info(
    map: MapArg, as_json: Annotated[bool, typer.Option("--json", help="One JSON object on stdout.")] = False
) -> None:
    """Traverses, places, bytes per table, settings and ES bins of a map."""
    from .reports import map_info

    with _user_errors():
        data = map_info(map)
    if as_json:
        _emit(data)
        return
    table = Table(title=f"{map}: {data['places']} places")
    for col in ("traverse", "places", "conditions", "created"):
        table.add_column(col)
    for t in data["traverses"]:
        table.add_row(t["name"], str(t["places"]), t["conditions"], t["created_at"])
    err.print(table)
    err.print("settings: " + ", ".join(f"{k}={v}" for k, v in data["settings"].items()))
    err.print("bytes: " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in data["bytes"].items()))
    if data["es"]["values"]:
        err.print("ES bins (low-utility clusters): " + str(data["es"]["low_clusters"]))
        err.print(
            f"clusters present per place: {data['clusters_per_place']:.2f} "
            f"of {data['settings']['num_clusters']}"
        )


# --------------------------------------------------------------------------------------------- utility


@app.command("utility")
def utility_cmd(
    map: MapArg,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object on stdout.")] = False,
    recompute: Annotated[
        bool, typer.Option(help="Recompute ES/PS in batch from the stored residuals.")
    ] = False,
    check: Annotated[
        bool,
        typer.Option(
            help="With --recompute: compare with the stored incremental state; exit 1 above 1e-6 relative."
        ),
    ] = False,
    places: Annotated[int, typer.Option(help="How many places' rankings to show (all with --json).")] = 10,
) -> None:
    """ES utility and bin per cluster, and per place its PS-ranked clusters."""
    from .reports import utility_report

    with _user_errors():
        data = utility_report(map, recompute=recompute)
    if as_json:
        _emit(data)
    else:
        table = Table(title=f"ES utility of {map} ({data['places']} places)")
        table.add_column("cluster")
        table.add_column("ES")
        table.add_column("bin")
        table.add_column("places present")
        for c in data["clusters"]:
            table.add_row(str(c["cluster"]), f"{c['es']:.5f}", c["bin"], str(c["places_present"]))
        err.print(table)
        for p in data["rankings"][:places]:
            err.print(f"place {p['place_id']} ({p['traverse']} #{p['seq_index']}): {p['ranking']}")
    if recompute:
        diff = data["max_relative_difference"]
        err.print(f"batch recompute vs stored incremental state: max relative difference {diff:.2e}")
        if check and diff > 1e-6:
            raise typer.Exit(1)


# ----------------------------------------------------------------------------------------------- query


@app.command()
def query(
    map: MapArg,
    source: SourceArg,
    mode: Annotated[
        str, typer.Option(help=f"Keypoint selection: {', '.join(SELECTION_MODES)}.")
    ] = _QUERY.mode,
    matcher: Annotated[str | None, typer.Option(help="Matcher (default: the map's).")] = None,
    estimator: EstimatorOpt = None,
    top_c: Annotated[int, typer.Option(help="Candidates retrieved by the global descriptor.")] = _QUERY.top_c,
    top_x: Annotated[
        int | None, typer.Option(help="Clusters kept by ps / es+ps (default 10 / X'-1).")
    ] = None,
    clusters: Annotated[str, typer.Option(help="Cluster list for --mode clusters, e.g. 0,3,5.")] = "",
    follow: Annotated[
        bool, typer.Option(help="Watch the folder and localize new files until Ctrl-C.")
    ] = False,
    top: Annotated[bool, typer.Option("--top", help="Include the top-C list with scores.")] = False,
    every: Annotated[int, typer.Option(help="Keep every N-th frame.")] = 1,
    threads: Annotated[int, typer.Option(help="Candidates verified in parallel.")] = _QUERY.threads,
    view: Annotated[
        bool, typer.Option(help="Push each result to a live web view (see `vprdb serve`).")
    ] = False,
    view_port: Annotated[int, typer.Option(help="Port of the live view.")] = 8080,
    sequence: Annotated[
        bool, typer.Option(help="Also filter over the trajectory (a causal Bayes filter over places).")
    ] = False,
    reset_every: Annotated[int, typer.Option(help="With --sequence: restart the filter every N frames.")] = 0,
    max_speed: MaxSpeedOpt = _SEQ.max_speed,
    jump_probability: JumpOpt = _SEQ.jump_probability,
    trust_mass: TrustOpt = _SEQ.trust_mass,
) -> None:
    """Localize a stream of frames: one JSON line per frame on stdout (a bad frame gives an error line).

    With --sequence each line gains "sequence": the filtered place, its belief mass, and whether the
    filter trusts the sequence or the single-frame answer ("answer" is the one to use).
    """
    from .pipeline import Localizer, TrajectoryTracker, answer_stream
    from .sources import open_source
    from .store import MapStore

    stop = threading.Event()
    with _user_errors():
        settings = QuerySettings(
            mode=mode,
            matcher=matcher,
            estimator=estimator,
            top_c=top_c,
            top_x=top_x,
            clusters=parse_clusters(clusters),
            threads=threads,
        )
        store = MapStore.open(map, readonly=True)
        localizer = Localizer(store, settings)
        live = _live_view(store, view_port) if view else None
        if live is not None:
            err.print(f"live view: {live.url}")
        tracker = None
        if sequence:
            seq = SequenceSettings(
                max_speed=max_speed, jump_probability=jump_probability, trust_mass=trust_mass
            )
            tracker = TrajectoryTracker(localizer, seq, reset_every=reset_every)
        frames = open_source(source, every=every, follow=follow, stop=stop)
        previous = signal.getsignal(signal.SIGINT)
        if follow:
            signal.signal(signal.SIGINT, lambda *_: stop.set())
        done = 0
        try:
            for answer in answer_stream(localizer, frames, tracker=tracker, with_top=top, keep_matches=view):
                _emit(answer.line)
                if answer.result is None:
                    continue
                if live is not None:
                    live.show_query(answer.frame, answer.result, localizer)
                done += 1
                total = answer.result.timings_ms["total"]
                err.print(f"\r{done} frames, last {total:.0f} ms ({1e3 / max(total, 1e-9):.1f} fps)", end="")
        finally:
            signal.signal(signal.SIGINT, previous)
            if live is not None:
                live.close()
            localizer.close()
            store.close()
        err.print()


def _live_view(store, port: int):
    from .viewer import LiveView

    return LiveView(store, port=port)


# ------------------------------------------------------------------------------------------------ eval


@app.command("eval")
def eval_cmd(
    map: MapArg,
    query_source: SourceArg,
    gt: Annotated[
        Path,
        typer.Option(
            help="Ground truth: CSV (query_image + reference_index | x,y | lat,lon) or a HEAPUtil .mat."
        ),
    ],
    tolerance: Annotated[
        float | None, typer.Option(help="Frames (reference_index GT) or metres (default P).")
    ] = None,
    matchers: Annotated[str, typer.Option(help="Comma-separated matchers, or 'all' compatible ones.")] = "",
    estimator: EstimatorOpt = None,
    modes: Annotated[str, typer.Option(help="Comma-separated selection modes.")] = ",".join(TABLE_MODES),
    clusters: Annotated[
        str,
        typer.Option(
            help="Cluster set for the Cluster Consistency row (default: top 10 by map-mean PS utility)."
        ),
    ] = "",
    top_c: Annotated[int, typer.Option(help="Candidates per query.")] = _QUERY.top_c,
    traverse: Annotated[
        str | None, typer.Option(help="Reference traverse for reference_index GT (default: the first).")
    ] = None,
    sweep_csv: Annotated[Path | None, typer.Option(help="Write the top-X sweep (PS, ES+PS) as CSV.")] = None,
    sweep_png: Annotated[Path | None, typer.Option(help="Plot the top-X sweep as PNG.")] = None,
    sweep_x: Annotated[
        str,
        typer.Option(
            help="Top-X values to sweep, e.g. 5,6,7 or 4-8 (default with --sweep-csv/--sweep-png: "
            "1..K). Runs the ps and es+ps modes among --modes at each X."
        ),
    ] = "",
    as_json: Annotated[bool, typer.Option("--json", help="Print the table as JSON on stdout.")] = False,
    csv_out: Annotated[Path | None, typer.Option("--csv", help="Write the table as CSV.")] = None,
    every: Annotated[int, typer.Option(help="Keep every N-th query frame.")] = 1,
    reverse: Annotated[bool, typer.Option(help="Feed the query stream in reverse order.")] = False,
    sequence: Annotated[
        bool, typer.Option(help="Add sequence-filtered rows (vanilla, es, ps, es+ps) to the table.")
    ] = False,
    max_speed: MaxSpeedOpt = _SEQ.max_speed,
    jump_probability: JumpOpt = _SEQ.jump_probability,
    trust_mass: TrustOpt = _SEQ.trust_mass,
) -> None:
    """The paper's Table I on your data: Recall@1/5/10/20, storage and time per mode and matcher."""
    from .evaluate import evaluate_source, plot_sweep, write_csv

    with _user_errors():
        with _progress() as bar:
            task = bar.add_task("eval", total=None, rate="")
            report, tol = evaluate_source(
                map,
                query_source,
                gt,
                tolerance=tolerance,
                matchers=[m for m in matchers.split(",") if m],
                every=every,
                reverse=reverse,
                sweep=sweep_x,
                sweep_all=bool(sweep_csv or sweep_png),
                modes=[m for m in modes.split(",") if m],
                top_c=top_c,
                clusters=parse_clusters(clusters),
                reference_traverse=traverse,
                estimator=estimator,
                sequence=SequenceSettings(
                    max_speed=max_speed, jump_probability=jump_probability, trust_mass=trust_mass
                )
                if sequence
                else None,
                progress=lambda n, total: bar.update(task, completed=n, total=total, rate=""),
            )
        for line in report.skipped:
            err.print(f"[yellow]skipped[/] {line}", highlight=False)
        if csv_out:
            write_csv(report.rows, csv_out)
        if sweep_csv:
            write_csv(report.sweep, sweep_csv)
        if sweep_png:
            plot_sweep(report.sweep, sweep_png)
    if as_json:
        _emit(
            {
                "rows": [r.as_dict() for r in report.rows],
                "queries": report.queries,
                "tolerance": tol,
                "top_c": top_c,
                "sweep": [r.as_dict() for r in report.sweep],
            }
        )
    err.print(eval_table(report.rows, f"{report.queries} queries, tolerance {tol:g}, C={top_c}"))
    if report.sweep:
        err.print(eval_table(report.sweep, "top-X sweep"))


def eval_table(rows, title: str) -> Table:
    table = Table(title=title)
    for col in ("mode", "matcher", "R@1", "R@5", "R@10", "R@20", "storage", "time"):
        table.add_column(col, justify="right" if col not in ("mode", "matcher") else "left")
    for r in rows:
        table.add_row(
            r.mode + ("" if r.top_x is None else f" X={r.top_x}") + (" +seq" if r.sequence else ""),
            r.matcher,
            *(f"{100 * r.recall[n]:.1f}" for n in (1, 5, 10, 20)),
            f"{r.storage:.2f}",
            "-" if r.mode == "global" else f"{r.time:.2f}",
        )
    return table


# ------------------------------------------------------------------------------------------------ view


@app.command()
def serve(
    map: MapArg,
    host: Annotated[
        str, typer.Option(help="Address to bind; the default keeps the view on this machine.")
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port of the web view.")] = 8080,
    mode: Annotated[
        str, typer.Option(help="Selection mode used to answer uploaded query images.")
    ] = _QUERY.mode,
) -> None:
    """Browse a map in the web browser: utility masks, kept keypoints, and matches of queries.

    Shows only images stored in the map. Upload a query image in the page to see why it matched.
    """
    from .viewer import serve as serve_map

    with _user_errors():
        err.print(f"serving {map} on http://{host}:{port} (Ctrl-C stops)")
        serve_map(map, host=host, port=port, block=True, query=QuerySettings(mode=mode))


@app.command()
def render(
    map: MapArg,
    place: Annotated[int, typer.Option(help="Place id (see `vprdb utility` or the web view).")],
    overlay: Annotated[str, typer.Option(help="es, ps, keypoints, clusters or image.")] = "es",
    out: Annotated[Path, typer.Option(help="PNG file to write.")] = Path("place.png"),
    mode: Annotated[str, typer.Option(help="Selection mode for the keypoints overlay.")] = _QUERY.mode,
) -> None:
    """Write a place's overlay (the same as the web view's) to a PNG, for reports."""
    from .render import render_place, write_png
    from .store import MapStore

    with _user_errors(), MapStore.open(map, readonly=True) as store:
        written = write_png(out, render_place(store, place, overlay, mode))
    err.print(f"wrote {written}")


# ---------------------------------------------------------------------------------------------- models


@app.command()
def models(
    check: Annotated[
        bool, typer.Option(help="Load every shipped model and run it once; exit 1 on any failure.")
    ] = False,
    image: Annotated[
        Path | None, typer.Option(help="Image to run the check on (default: a synthetic one).")
    ] = None,
) -> None:
    """List the model registry (name, kind, weights, licence); --check loads and times each one."""
    from .models import list_models

    table = Table(title="vprdb models")
    for col in ("name", "kind", "weights", "licence"):
        table.add_column(col)
    for spec in list_models():
        table.add_row(spec.name, spec.kind, spec.weights, spec.licence)
    err.print(table)
    if not check:
        return
    from .models.check import check_models

    with _user_errors():
        img = None
        if image is not None:
            from .images import decode_image, to_working

            img = to_working(decode_image(image.read_bytes(), str(image)))
        results = check_models(img)
    failed = 0
    for name, ok, ms, message in results:
        failed += not ok
        status = "[green]ok[/]" if ok else "[red]FAILED[/]"
        err.print(f"{name:20s} {status} {ms:8.1f} ms  {message}", highlight=False)
    if failed:
        raise typer.Exit(1)


# ------------------------------------------------------------------------------------------------ copy


@app.command()
def copy(
    src: Annotated[str, typer.Argument(help="Map to copy: a DuckDB file or an SQLAlchemy URL.")],
    dst: Annotated[
        str, typer.Argument(help="New map: a DuckDB path that does not exist, or an empty database.")
    ],
) -> None:
    """Copy a map losslessly between backends (DuckDB file <-> PostgreSQL), ids and utility sums included."""
    from .store.transfer import copy_map

    with _user_errors():
        report = copy_map(src, dst)
    rows = ", ".join(f"{name} {n}" for name, n in report.rows.items())
    err.print(f"copied {src} -> {dst} at schema {report.revision} in {report.seconds:.1f} s ({rows})")


# --------------------------------------------------------------------------------------------- compact


@app.command()
def compact(
    map: MapArg,
    mode: Annotated[
        str, typer.Option(help=f"Selection whose kept clusters stay: {', '.join(UTILITY_MODES)}.")
    ] = _QUERY.mode,
    top_x: Annotated[
        int | None, typer.Option(help="Clusters kept by ps / es+ps (default 10 / X'-1), as in query.")
    ] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Count what would go; write nothing.")] = False,
    batch_size: Annotated[int, typer.Option(help="Places per transaction.")] = 64,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object on stdout.")] = False,
) -> None:
    """Delete, for good, each place's keypoints outside the clusters a selection mode keeps.

    The selection is the one `query --mode MODE` makes now; afterwards a vanilla query reads what an
    ES+PS query read before. A killed run leaves each place whole or compacted; re-running it changes
    nothing. DuckDB does not shrink a file on delete (later ingests reuse the space): `vprdb copy MAP
    NEW.vprdb` writes a compact file.
    """
    from .compaction import compact as compact_store
    from .store import MapStore

    with _user_errors(), MapStore.open(map, readonly=dry_run) as store, _progress() as bar:
        tasks: list = []  # the bar appears with the first batch: none for a dry run or a compacted map

        def on_batch(done: int, total: int) -> None:
            if not tasks:
                tasks.append(bar.add_task(f"compact {mode}", total=total, rate=""))
            task = tasks[0]
            elapsed = bar.tasks[task].elapsed or 1e-9
            bar.update(task, completed=done, total=total, rate=f"{done / elapsed:.0f} places/s")

        report = compact_store(store, mode, top_x, dry_run=dry_run, batch_size=batch_size, progress=on_batch)
    if as_json:
        _emit(report.as_dict())
    verb = "would drop" if dry_run else "dropped"
    before, after = report.keypoints_before, report.keypoints_after
    err.print(
        f"{map} ({mode}, top X {'default' if top_x is None else top_x}): {report.places} places, "
        f"{verb} keypoints of {report.places_changed}; keypoints {before} -> {after} ({report.ratio:.3f}x)"
    )
    err.print(
        f"keypoint bytes per place: {report.keypoint_bytes_per_place(before):.0f} -> "
        f"{report.keypoint_bytes_per_place(after):.0f} ({report.bytes_per_keypoint} B a keypoint)"
    )
    if report.file_bytes_after is not None:
        err.print(
            f"file: {report.file_bytes_before / 1e6:.1f} MB -> {report.file_bytes_after / 1e6:.1f} MB "
            f"(DuckDB keeps freed space; `vprdb copy {map} NEW.vprdb` writes a compact file)"
        )


# -------------------------------------------------------------------------------------------------- db


@db_app.command("upgrade")
def db_upgrade(map: MapArg) -> None:
    """Migrate a map's schema to this vprdb's revision."""
    from .store import upgrade_map

    with _user_errors():
        before, after = upgrade_map(map)
    err.print(f"{map}: schema {before} -> {after}")


# ------------------------------------------------------------------------------------------------ demo


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Folder for the synthetic traverses and the demo map.")] = Path(
        "demo"
    ),
    frames: Annotated[int, typer.Option(help="Frames per traverse.")] = 60,
    seed: Annotated[int, typer.Option(help="Seed of the synthetic street.")] = 0,
) -> None:
    """The whole job on an embedded synthetic street: build a map, query the second traverse, evaluate."""
    from .demo import run_demo

    with _user_errors(), _progress() as bar:
        tasks = {
            "ingest": bar.add_task("ingest reference", total=frames, rate=""),
            "query": bar.add_task("query + evaluate", total=frames, rate=""),
        }
        result = run_demo(
            out,
            frames=frames,
            seed=seed,
            log=bar.console.print,
            progress=lambda stage, done, total: bar.update(tasks[stage], completed=done, total=total),
        )
    err.print(
        eval_table(
            result.report.rows, f"synthetic street: {result.report.queries} queries, tolerance 2 frames, C=20"
        )
    )
    err.print(
        f"\nmap: {result.map_path}\nopen the web view:  vprdb serve {result.map_path}   "
        "(.venv/bin/vprdb if the environment is not activated; then browse http://127.0.0.1:8080)"
    )
