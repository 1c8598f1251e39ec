"""Commands that localize frames against a map: query (a stream) and eval (the paper's table)."""

from __future__ import annotations

import signal
import threading
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from ..config import (
    PER_PLACE_MODES,
    SELECTION_MODES,
    TABLE_MODES,
    QuerySettings,
    SequenceSettings,
    parse_clusters,
)
from ..errors import VprdbError
from .app import (
    QUERY_DEFAULTS,
    SEQ_DEFAULTS,
    EstimatorOpt,
    FormatOpt,
    JumpOpt,
    MapArg,
    MaxSpeedOpt,
    ScoringOpt,
    SoftPowerOpt,
    SourceArg,
    TrustOpt,
    VerifyAllOpt,
    app,
    check_new_file,
    check_new_folder,
    check_port,
    emit,
    err,
    progress_bar,
    styled,
    user_errors,
)
from .interrupts import on_ctrl_c

# ----------------------------------------------------------------------------------------------- query


QuerySourceArg = Annotated[
    str,
    typer.Argument(
        help="Frames: a folder, a glob ('imgs/*.jpg'), a video, a CSV manifest, a HEAPUtil .mat, '-' for "
        "image paths on stdin, or live: a camera (camera:N for OpenCV's device N, or /dev/videoN) or a "
        "stream URL (rtsp://, rtsps://, http://, https://)."
    ),
]


@app.command()
def query(
    map: MapArg,
    source: QuerySourceArg,
    mode: Annotated[
        str,
        typer.Option(
            help=f"Keypoint selection: {', '.join(SELECTION_MODES)}. The soft modes keep the keypoints of "
            "vanilla (ps-soft) or es (es+ps-soft) and weigh each inlier by its cluster's PS utility "
            "instead of dropping clusters (see --soft-power)."
        ),
    ] = QUERY_DEFAULTS.mode,
    matcher: Annotated[str | None, typer.Option(help="Matcher (default: the map's).")] = None,
    estimator: EstimatorOpt = None,
    scoring: ScoringOpt = QUERY_DEFAULTS.scoring,
    soft_power: SoftPowerOpt = QUERY_DEFAULTS.soft_power,
    top_c: Annotated[
        int,
        typer.Option(
            help="Candidates retrieved by the global descriptor, for each traverse that sees their places "
            "(a map of T traverses of one route verifies T x C; drives down other streets add none)."
        ),
    ] = QUERY_DEFAULTS.top_c,
    top_x: Annotated[
        int | None, typer.Option(help="Clusters kept by ps / es+ps (default 10 / X'-1).")
    ] = None,
    clusters: Annotated[str, typer.Option(help="Cluster list for --mode clusters, e.g. 0,3,5.")] = "",
    follow: Annotated[
        bool, typer.Option(help="Watch the folder and localize new files until Ctrl-C.")
    ] = False,
    live: Annotated[
        bool,
        typer.Option(
            "--live",
            help="Play a video file as a live source, as if a camera sent it (a camera or a stream URL "
            "is always live).",
        ),
    ] = False,
    live_fps: Annotated[
        float | None,
        typer.Option(
            help="Pace a video file played live at N frames/s, as a camera would (implies --live; "
            "without it the file is read as fast as it decodes).",
        ),
    ] = None,
    top: Annotated[bool, typer.Option("--top", help="Include the top-C list with scores.")] = False,
    every: Annotated[int, typer.Option(help="Keep every N-th frame.")] = 1,
    threads: Annotated[int, typer.Option(help="Candidates verified in parallel.")] = QUERY_DEFAULTS.threads,
    view: Annotated[
        bool, typer.Option(help="Push each result to a live web view (see `vprdb serve`).")
    ] = False,
    view_port: Annotated[int, typer.Option(help="Port of the live view.")] = 8080,
    sequence: Annotated[
        bool, typer.Option(help="Also filter over the trajectory (a causal Bayes filter over places).")
    ] = False,
    reset_every: Annotated[int, typer.Option(help="With --sequence: restart the filter every N frames.")] = 0,
    max_speed: MaxSpeedOpt = SEQ_DEFAULTS.max_speed,
    jump_probability: JumpOpt = SEQ_DEFAULTS.jump_probability,
    trust_mass: TrustOpt = SEQ_DEFAULTS.trust_mass,
    verify_all: VerifyAllOpt = False,
) -> None:
    """Localize a stream of frames: one JSON line per frame on stdout (a bad frame gives an error line).

    With --sequence each line gains "sequence": the filtered place, its belief mass, and whether the
    filter trusts the sequence or the single-frame answer ("answer" is the one to use).

    A live source (`camera:0`, `/dev/video0`, `rtsp://host/stream`, `http://host/video.mjpg`, or a video
    file with --live) is read as fast as it delivers; each frame localized is the newest one, and its line
    gains "dropped": the frames that arrived meanwhile and were skipped (other sources' lines have no
    "dropped"). The totals (read, answered, dropped) come on stderr at the end. A camera or stream that
    stops is reopened after 0.5 s, doubling to 8 s, 6 attempts, a note on stderr for each; a URL's user
    and password are shown as ***. Ctrl-C ends a live or --follow query cleanly.
    """
    from ..pipeline import Localizer, TrajectoryTracker, answer_stream
    from ..sequence import check_settings
    from ..sources import LiveFrames, is_live, open_source
    from ..store import MapStore

    stop = threading.Event()
    with user_errors():
        if view:
            check_port(view_port, "--view-port")
        if reset_every < 0:
            raise VprdbError(f"--reset-every must be >= 0, 0 for never (got {reset_every})")
        seq = SequenceSettings(
            max_speed=max_speed,
            jump_probability=jump_probability,
            trust_mass=trust_mass,
            verify_reach=None if verify_all else SEQ_DEFAULTS.verify_reach,
        )
        if sequence:
            check_settings(seq)  # before the models load
        settings = QuerySettings(
            mode=mode,
            matcher=matcher,
            estimator=estimator,
            top_c=top_c,
            top_x=top_x,
            clusters=parse_clusters(clusters),
            threads=threads,
            scoring=scoring,
            soft_power=soft_power,
            decisive_z=None if verify_all else QUERY_DEFAULTS.decisive_z,
        )
        store = MapStore.open(map, readonly=True)
        done = skipped = 0
        progress_shown = threading.Event()  # a progress line is open on stderr (no newline yet)

        def end_progress_line() -> None:
            if progress_shown.is_set():
                progress_shown.clear()
                err.print()

        def note(line: str) -> None:  # from the live reader's thread
            end_progress_line()
            err.print(line, highlight=False, soft_wrap=True)

        frames = open_source(  # before the models load: a source that cannot open fails at once
            source,
            every=every,
            follow=follow,
            stop=stop,
            live=live or live_fps is not None or is_live(source),
            live_fps=live_fps,
            notify=note,
        )
        localizer = Localizer(store, settings)
        viewer = _live_view(store, view_port) if view else None
        if viewer is not None:
            err.print(f"live view: {viewer.url}")
        tracker = TrajectoryTracker(localizer, seq, reset_every=reset_every) if sequence else None
        streaming = isinstance(frames, LiveFrames)
        previous = signal.getsignal(signal.SIGINT)
        if follow or streaming:
            on_ctrl_c(lambda *_: stop.set())
        try:
            for answer in answer_stream(localizer, frames, tracker=tracker, with_top=top, keep_matches=view):
                emit(answer.line)
                if answer.result is None:
                    skipped += 1
                    continue
                if viewer is not None:
                    viewer.show_query(answer.frame, answer.result, localizer)
                done += 1
                total = answer.result.timings_ms["total"]
                dropped = f", {frames.dropped} dropped" if streaming else ""
                err.print(
                    f"\r{done} frames, last {total:.0f} ms ({1e3 / max(total, 1e-9):.1f} fps){dropped}",
                    end="",
                )
                progress_shown.set()
        finally:
            on_ctrl_c(previous)
            end_progress_line()
            if streaming:
                frames.close()
                err.print(
                    f"{frames.name}: {frames.read} frames read, {frames.taken} answered, "
                    f"{frames.dropped} dropped",
                    highlight=False,
                    soft_wrap=True,
                )
            if viewer is not None:
                viewer.close()
            localizer.close()
            store.close()
        if skipped and not done:
            raise VprdbError(
                f"{source}: no frame could be localized ({skipped} skipped; see the error lines on stdout)"
            )


def _live_view(store, port: int):
    from ..viewer import LiveView

    return LiveView(store, port=port)


# ------------------------------------------------------------------------------------------------ eval


@app.command("eval")
def eval_cmd(
    map: MapArg,
    query_source: SourceArg,
    gt: Annotated[
        Path | None,
        typer.Option(
            help="Ground truth: CSV (query_image + reference_index | reference_indices | x,y | lat,lon), "
            "a HEAPUtil .mat or a VPR-Bench ground_truth_new.npy. Not needed for vpr-methods queries "
            "(positions in the file names) or a VPR-Bench query/ folder."
        ),
    ] = None,
    fmt: Annotated[str, FormatOpt] = "auto",
    tolerance: Annotated[
        float | None,
        typer.Option(
            help="Frames (index GT; default 2 for reference_index, 0 for lists of positives) or metres "
            "(default: 25 for vpr-methods names, else the map's P)."
        ),
    ] = None,
    matchers: Annotated[str, typer.Option(help="Comma-separated matchers, or 'all' compatible ones.")] = "",
    estimator: EstimatorOpt = None,
    scoring: ScoringOpt = QUERY_DEFAULTS.scoring,
    modes: Annotated[
        str,
        typer.Option(
            help=f"Comma-separated selection modes, of {', '.join(SELECTION_MODES)} (the soft modes "
            "share the matching of the cut whose keypoints they read: vanilla, es)."
        ),
    ] = ",".join(TABLE_MODES),
    soft_power: SoftPowerOpt = QUERY_DEFAULTS.soft_power,
    clusters: Annotated[
        str,
        typer.Option(
            help="Cluster set for the Cluster Consistency row (default: top 10 by map-mean PS utility)."
        ),
    ] = "",
    top_c: Annotated[
        int,
        typer.Option(
            help="Candidates per query, for each traverse that sees their places (T traverses of one "
            "route: T x C)."
        ),
    ] = QUERY_DEFAULTS.top_c,
    traverse: Annotated[
        str | None,
        typer.Option(
            help="The traverse whose frames an index GT counts (default: the first), or 'all': a map of "
            "aligned traverses (frame i of each taken at the same place, e.g. two passes of one route "
            "ingested with --frame-positions), where index i is right on every traverse, each within "
            "the tolerance. Traverses that end at different frames are refused: name one."
        ),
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
    pr_png: Annotated[
        Path | None, typer.Option(help="Plot precision-recall of trusting answers by confidence, as PNG.")
    ] = None,
    recall_png: Annotated[Path | None, typer.Option(help="Plot Recall@N for N = 1..C as PNG.")] = None,
    per_query_csv: Annotated[
        Path | None,
        typer.Option(
            help="Write a line per query and row (with --sequence also the filtered 'MODE +seq' rows): "
            "answer, correct, score, confidence, first hit."
        ),
    ] = None,
    report_dir: Annotated[
        Path | None,
        typer.Option(
            "--report",
            help="Write image strips of the worst queries into this folder: wrong answer | query | first "
            "correct candidate, each place's inlier matches drawn to the query (red: the wrong answer's, "
            "green: the correct place's; a correct place retrieval missed is the one nearest the truth), "
            "listed in index.html and index.csv. Worst: wrong answers only, the first correct candidate "
            "ranked deepest first (none in the shortlist deepest of all), then the highest-scored mistakes.",
        ),
    ] = None,
    report_count: Annotated[int, typer.Option(help="With --report: at most this many strips.")] = 20,
    report_mode: Annotated[
        str | None,
        typer.Option(help="With --report: the row shown (default: es+ps if among --modes, else the first)."),
    ] = None,
    force: Annotated[
        bool,
        typer.Option(
            "--force",
            help="Overwrite the files that --csv, --sweep-csv, --per-query-csv, the three PNG options and "
            "--report name.",
        ),
    ] = False,
    every: Annotated[int, typer.Option(help="Keep every N-th query frame.")] = 1,
    reverse: Annotated[bool, typer.Option(help="Feed the query stream in reverse order.")] = False,
    sequence: Annotated[
        bool,
        typer.Option(help=f"Add sequence-filtered rows (of {', '.join(PER_PLACE_MODES)}) to the table."),
    ] = False,
    max_speed: MaxSpeedOpt = SEQ_DEFAULTS.max_speed,
    jump_probability: JumpOpt = SEQ_DEFAULTS.jump_probability,
    trust_mass: TrustOpt = SEQ_DEFAULTS.trust_mass,
    verify_all: VerifyAllOpt = False,
) -> None:
    """The paper's Table I on your data: Recall@1/5/10/20, storage and time per mode and matcher.

    And when to trust an answer: over each answer's confidence (the one `vprdb query` writes per frame),
    the precision-recall AUC (average precision), the recall at 100% precision and the confidence above
    which 99% of the answers were right (single frame and, with --sequence, filtered).
    """
    from ..evaluate import (
        FailureReport,
        evaluate_source,
        plot_pr,
        plot_recall,
        plot_sweep,
        write_csv,
        write_per_query,
    )

    with user_errors():
        outputs = {
            "--csv": csv_out,
            "--sweep-csv": sweep_csv,
            "--sweep-png": sweep_png,
            "--pr-png": pr_png,
            "--recall-png": recall_png,
            "--per-query-csv": per_query_csv,
        }
        for option, path in outputs.items():
            check_new_file(path, force, option)
        failures = None
        if report_dir is not None:
            failures = FailureReport(report_dir, report_count, report_mode)
            check_new_folder(report_dir, "--report")
            if report_dir.is_dir():
                check_new_file(report_dir / "index.csv", force, "--report")
        if tolerance is not None and not 0 <= tolerance < float("inf"):
            raise VprdbError(f"--tolerance must be a finite number >= 0 (got {tolerance})")
        with progress_bar() as bar:
            task = bar.add_task("eval", total=None, rate="")
            report, tol = evaluate_source(
                map,
                query_source,
                gt,
                fmt=fmt,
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
                report=failures,
                estimator=estimator,
                scoring=scoring,
                soft_power=soft_power,
                decisive_z=None if verify_all else QUERY_DEFAULTS.decisive_z,
                sequence=SequenceSettings(
                    max_speed=max_speed,
                    jump_probability=jump_probability,
                    trust_mass=trust_mass,
                    verify_reach=None if verify_all else SEQ_DEFAULTS.verify_reach,
                )
                if sequence
                else None,
                progress=lambda n, total: bar.update(
                    task, completed=n, total=total, rate=_rate(bar, task, n)
                ),
            )
        for line in report.skipped:
            err.print(styled("skipped", "yellow", line), highlight=False, soft_wrap=True)
        if csv_out:
            write_csv(report.rows, csv_out)
        if sweep_csv:
            write_csv(report.sweep, sweep_csv)
        if sweep_png:
            plot_sweep(report.sweep, sweep_png)
        if pr_png:
            plot_pr(report.rows, pr_png)
        if recall_png:
            plot_recall(report.rows, report.correct, recall_png)
        if per_query_csv:
            write_per_query(
                report.rows, report.traces, report.correct, report.places, per_query_csv, report.filtered
            )
        if report_dir is not None:
            err.print(f"report: {len(report.strips)} strips of wrong answers in {report_dir} (index.html)")
    if as_json:
        emit(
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
    err.print(trust_table(report.rows))


def _rate(bar, task, done: int) -> str:
    elapsed = bar.tasks[task].elapsed or 1e-9
    return f"{done / elapsed:.2f} frames/s"


def eval_table(rows, title: str) -> Table:
    table = Table(title=title)
    for col in ("mode", "matcher", "R@1", "R@5", "R@10", "R@20", "storage", "time"):
        table.add_column(col, justify="right" if col not in ("mode", "matcher") else "left")
    for r in rows:
        table.add_row(
            _row_name(r),
            r.matcher,
            *(f"{100 * r.recall[n]:.1f}" for n in (1, 5, 10, 20)),
            f"{r.storage:.2f}",
            "-" if r.mode == "global" else f"{r.time:.2f}",
        )
    return table


def _row_name(r) -> str:
    return r.mode + ("" if r.top_x is None else f" X={r.top_x}") + (" +seq" if r.sequence else "")


def trust_table(rows) -> Table:
    """Per row: how far its answers can be trusted (precision-recall over their confidence).

    `vprdb query` writes the same confidence per frame; the global row has none and is ranked by distance.
    """
    table = Table(title="when to trust an answer (precision-recall over its confidence)")
    for col in ("mode", "matcher", "PR AUC", "R@100%P", "confidence for 99%P"):
        table.add_column(col, justify="right" if col not in ("mode", "matcher") else "left")
    for r in rows:
        if r.pr is None:
            continue
        threshold = r.trust_threshold
        if threshold is None:
            cell = "not reached"
        elif r.mode == "global":
            cell = f"distance <= {-threshold:.4g}"
        else:
            cell = f">= {threshold:.4g}"
        table.add_row(
            _row_name(r),
            r.matcher,
            f"{100 * r.pr.average_precision:.1f}",
            f"{100 * r.pr.recall_at_full_precision:.1f}",
            cell,
        )
    return table
