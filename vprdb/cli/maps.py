"""Commands that make, fill, inspect and maintain a map: init, ingest, info, utility, copy, compact, db."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from ..config import UTILITY_MODES, map_settings
from ..errors import VprdbError
from .app import (
    QUERY_DEFAULTS,
    FormatOpt,
    MapArg,
    SourceArg,
    app,
    db_app,
    emit,
    err,
    fail,
    progress_bar,
    styled,
    user_errors,
    visible,
)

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
    utility_estimator: Annotated[
        str | None,
        typer.Option(help="Engine the map starts with: 'exact' (default) or 'sampled' (bounded cost)."),
    ] = None,
    utility_switch_at: Annotated[
        int | None,
        typer.Option(
            help="An exact map moves to the sampled estimator when it reaches this many places "
            "(default 10000; 0: never)."
        ),
    ] = None,
    utility_samples: Annotated[
        int | None, typer.Option(help="Reservoir size M of the sampled estimator (default 1024).")
    ] = None,
    utility_refresh: Annotated[
        int | None,
        typer.Option(
            help="Sampled estimator: stalest places re-estimated after each new place, R (default 2; "
            "0 never). Every estimate then dates from a map at least R/(R+1) of today's."
        ),
    ] = None,
) -> None:
    """Create an empty map with its settings fixed (they are stored in the map).

    Utility engines. `exact` (where a map starts) keeps every ES/PS sum exact (equal to a batch
    recompute); each new place costs O(N K D) and updates a row of every place it is a negative of, and
    an ingest re-reads all sums at start. `sampled` measures each new place's PS against a fixed
    reservoir of M places (the M smallest seeded hashes of image content, so the same map gives the same
    reservoir whatever the order), corrected by the exact mean squared distance to all negatives (from
    running sums); an insert costs O(M K D) and writes only its own rows.

    A map moves to the estimator when it reaches --utility-switch-at places (default 10000, once, in
    the ingest that gets there: about 7 s at 10k places on 2 cores; 0 keeps it exact for good), from
    the start with --utility-estimator sampled, or on `vprdb utility MAP --estimator sampled`; the change
    is recorded in the map (`vprdb utility MAP` shows it). At 10k places an exact ingest ran at 5.1-6.4
    images/s past its start-up, one under the estimator at 7.7. Readers (queries, the
    viewer, compaction) estimate each place they read against the map as it is then: on a 10k-place
    synthetic map (M=1024) grown place by place as ingest grows it (exact to 2k places, then each place
    estimated when it came), the ES+PS kept cluster sets a query reads equal the exact engine's for
    0.984 of the places, as with the whole map estimated at once, ES bins identical (at 30k places
    0.972, and 0.989 with --utility-samples 4096: a larger map needs a larger reservoir). The stored
    estimates date from when each place came; each insert also re-estimates the R stalest against
    today's map (--utility-refresh), so none dates from a map smaller than R/(R+1) of today's (they
    agree for 0.728 with R=2). README "How big can a map get" has the figures.
    """
    from ..store import MapStore

    with user_errors():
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
            utility_estimator=utility_estimator,
            utility_switch_at=utility_switch_at,
            utility_samples=utility_samples,
            utility_refresh=utility_refresh,
        )
        _check_models(settings)
        MapStore.create(map, settings).close()
    err.print(
        f"created map {map} ({settings.encoder} K={settings.num_clusters}, {settings.extractor}, "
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
    fmt: Annotated[str, FormatOpt] = "auto",
) -> None:
    """Add a traverse to a map; creates the map with default settings if it does not exist.

    Re-running the same ingest is idempotent (frames are identified by sha256) and resumes a killed run.
    A VPR-methods `database/` folder (`@east@north@...@.jpg` names) gives metric positions by itself.
    """
    from ..pipeline import Ingestor, refresh_calibration
    from ..pipeline.calibration import stored_record
    from ..sources import VPR_METHODS_TOLERANCE, detect_format, open_source

    with user_errors():
        if not traverse.strip():
            raise VprdbError("--traverse needs a name (got an empty one)")
        if batch_size < 1:
            raise VprdbError(f"--batch-size must be >= 1 (got {batch_size})")
        layout = detect_format(source, fmt) if positions is None else "plain"
        frames = open_source(  # checks the source before a map is created for it
            source,
            every=every,
            positions=positions,
            allow_outside=allow_outside,
            mat_part=mat_part,
            layout=layout,
        )
        named = layout == "vpr-methods"
        metric_source = named or positions is not None or Path(source).suffix.lower() in (".csv", ".mat")
        store = _open_or_create(
            map,
            "frames" if frame_positions else ("metres" if metric_source else None),
            # the layout's own idea of a positive place, so that the utility's negatives agree with it
            VPR_METHODS_TOLERANCE if named and not frame_positions else None,
        )
        with store, progress_bar() as bar:
            if frame_positions and store.settings.position_kind != "frames":
                raise VprdbError(f"{map}: this map uses metric positions; drop --frame-positions")
            task = bar.add_task(f"ingest {visible(traverse)}", total=None, rate="")

            def on_event(kind: str, payload: dict) -> None:
                if kind == "bad":
                    bar.console.print(
                        styled("skipped", "yellow", payload["error"]), highlight=False, soft_wrap=True
                    )
                elif kind == "estimator":
                    bar.console.print(
                        f"the map reached {payload['places']} places: its utility now follows the "
                        f"{payload['engine']} estimator (recorded in the map)"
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
            if store.index_due():
                bar.console.print(index_line(*_store_index(store, bar, refit=False)))
            if store.place_count() and (report.ingested or stored_record(store)[0] is None):
                calibration = refresh_calibration(store)
                bar.console.print(
                    calibration_line(calibration) if calibration else kept_calibration_line(store)
                )
    err.print(
        f"ingested {report.ingested}, skipped {report.bad}, duplicates {report.duplicates} "
        f"in {report.seconds:.1f} s ({report.rate:.2f} img/s)"
    )
    if report.bad and not report.ingested and not report.duplicates:
        fail(f"{source}: no frame could be ingested ({report.bad} skipped; see the reasons above)")


def _store_index(store, bar, refit: bool) -> tuple[bool, int, int]:
    """Store the map's compressed global index with a progress bar; (fitted, codes written, places)."""
    task = bar.add_task("global index", total=None, rate="")
    fitted, coded = store.store_global_index(
        refit=refit, progress=lambda done, total: bar.update(task, completed=done, total=total)
    )
    return fitted, coded, store.place_count()


def index_line(fitted: bool, coded: int, places: int) -> str:
    what = "fitted the global index on a sample of the map and stored it" if fitted else "global index"
    return f"{what}: {coded} places coded ({places} in the map; new places are coded as they come)"


@app.command("index")
def index_cmd(
    map: MapArg,
    refit: Annotated[
        bool,
        typer.Option(help="Fit the index again on today's map and re-code every place (once it grew a lot)."),
    ] = False,
) -> None:
    """Store a large map's compressed global index in the map, so that a query reads it at its start.

    From 50000 places a query retrieves through a compressed index (PCA to 128 dimensions, coarse
    lists): fitted once on a sample of the map, each place coded with 512 bytes. `ingest` stores it
    when a map reaches that size, and codes each new place as it stores it; without it every query
    fits the index and projects every place's descriptor at its start (at 100k places on 2 cores,
    a start of 11 s instead of 3). This command stores it for a map made before, finishes an
    interrupted one, or refits it. A smaller map is searched exactly and does not read the stored
    index until it grows.
    """
    from ..store import EXACT_INDEX_BELOW, MapStore

    with user_errors(), MapStore.open(map) as store:
        if store.place_count() < 2:
            raise VprdbError(f"{map}: a global index needs at least 2 places")
        with progress_bar() as bar:
            line = index_line(*_store_index(store, bar, refit=refit))
        err.print(line)
        if store.place_count() < EXACT_INDEX_BELOW:
            err.print(f"(below {EXACT_INDEX_BELOW} places queries scan every descriptor exactly)")


def calibration_line(calibration) -> str:
    if not calibration.pairs:
        return "scoring calibration: the map is too small for wrong pairs (the shortlist alone is the null)"
    return (
        f"scoring calibration: {calibration.pairs} wrong place pairs of the map verify with up to "
        f"{math.expm1(calibration.floor):.0f} inliers (95%)"
    )


def kept_calibration_line(store) -> str:
    from ..pipeline.calibration import RECALIBRATE_GROWTH

    measured_at = (store.calibration() or {}).get("places")
    return (
        f"scoring calibration: kept the one measured at {measured_at} places "
        f"(the map grew by {RECALIBRATE_GROWTH:.0%} or less since; `vprdb calibrate` measures it now)"
    )


@app.command()
def calibrate(map: MapArg) -> None:
    """Measure how the map's own wrong place pairs verify, for the fused score (`ingest` does this too,
    once the map has grown by more than a tenth since the last measurement).

    The fused score weighs a candidate's inliers against this noise: on a map whose wrong places verify
    well (repetitive texture), verification must be decisive to override the global order. Label-free:
    wrong pairs are random places far apart on the map. Needed once for maps made before calibration.
    """
    from ..pipeline import calibrate_map
    from ..store import MapStore

    with user_errors(), MapStore.open(map) as store:
        if store.place_count() == 0:
            raise VprdbError(f"{map}: the map has no places yet (ingest a traverse first)")
        err.print(calibration_line(calibrate_map(store)))


def _open_or_create(map: str, position_kind: str | None, radius: float | None = None):
    from ..store import MapStore

    if "://" not in map and not Path(map).exists():
        settings = map_settings(position_kind=position_kind or "frames", positive_radius=radius)
        _check_models(settings)
        err.print(
            f"creating map {map} with default settings ({settings.position_kind} positions; "
            "see `vprdb init --help` to choose)"
        )
        return MapStore.create(map, settings)
    return MapStore.open(map)


def _check_models(settings) -> None:
    from ..models import check_map_models

    check_map_models(
        settings.encoder,
        settings.extractor,
        settings.matcher,
        settings.encoder_weights,
        settings.extractor_weights,
    )


# ------------------------------------------------------------------------------------------------ info


@app.command()
def info(
    map: MapArg, as_json: Annotated[bool, typer.Option("--json", help="One JSON object on stdout.")] = False
) -> None:
    """Traverses, places, bytes per table, settings, global index, scoring calibration and ES bins of a
    map."""
    from ..reports import map_info

    with user_errors():
        data = map_info(map)
    if as_json:
        emit(data)
        return
    table = Table(title=f"{map}: {data['places']} places")
    for col in ("traverse", "places", "conditions", "created"):
        table.add_column(col)
    for t in data["traverses"]:
        table.add_row(t["name"], str(t["places"]), t["conditions"], t["created_at"])
    err.print(table)
    err.print("settings: " + ", ".join(f"{k}={v}" for k, v in data["settings"].items()))
    err.print("bytes: " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in data["bytes"].items()))
    index = data["global_index"]
    if index["kind"] == "exact":
        err.print(f"global index: exact scan (below {index['exact_below']} places)")
    elif index["kind"] == "stored":
        err.print(
            f"global index: compressed, stored in the map (fitted at {index['fitted_at']} places; "
            f"{index['coded']} of {data['places']} coded)"
        )
    else:
        err.print("global index: compressed, fitted at each query start (`vprdb index MAP` stores it)")
    err.print(calibration_summary(map, data["calibration"]))
    if data["es"]["values"]:
        err.print("ES bins (low-utility clusters): " + str(data["es"]["low_clusters"]))
        err.print(
            f"clusters present per place: {data['clusters_per_place']:.2f} "
            f"of {data['settings']['num_clusters']}"
        )


def calibration_summary(map: str, calibration: dict) -> str:
    if calibration["state"] == "none":
        return (
            f"scoring calibration: none yet (`vprdb calibrate {map}` measures it; until then a query's "
            "shortlist is its only measure of chance)"
        )
    if calibration["state"] == "unreadable":
        return (
            "scoring calibration: its record does not read; queries measure one in memory, the next "
            f"ingest or `vprdb calibrate {map}` stores a new one"
        )
    when = "" if calibration["places"] is None else f" at {calibration['places']} places"
    by = "" if calibration["verifier"] is None else f" by {calibration['verifier']}"
    return (
        f"scoring calibration: measured{when}{by}; {calibration['pairs']} wrong place pairs verify with "
        f"up to {calibration['floor_inliers']:.0f} inliers (95%)"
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
            help="Compare the stored sums with a recompute under the map's engine (exact: a batch "
            "recompute; sampled: the estimator replayed in commit order, refreshes included); exit 1 "
            "above 1e-6 relative. Implies --recompute."
        ),
    ] = False,
    estimator: Annotated[
        str | None,
        typer.Option(
            help="Move the map to this engine ('exact' or 'sampled'), recomputing its sums in one "
            "transaction; recorded in the map. 'sampled' on a sampled map re-estimates every place "
            "against the map as it is now. Exact is O(N^2): for maps of up to some 20k places."
        ),
    ] = None,
    samples: Annotated[
        int | None, typer.Option(help="With --estimator sampled: a new reservoir size M for the map.")
    ] = None,
    places: Annotated[int, typer.Option(help="How many places' rankings to show (all with --json).")] = 10,
) -> None:
    """ES utility and bin per cluster, and per place its PS-ranked clusters; the map's utility engine."""
    from ..reports import utility_report

    recompute = recompute or check
    with user_errors():
        if samples is not None and estimator is None:
            raise VprdbError("--samples goes with --estimator sampled")
        if estimator is not None:
            from ..pipeline import switch_estimator
            from ..store import MapStore

            with MapStore.open(map) as store:
                moved = switch_estimator(store, estimator, "vprdb utility --estimator", samples)
            if moved["changed"]:
                err.print(
                    f"{map}: utility moved {moved['from']} -> {moved['engine']} ({moved['places']} places)"
                )
            else:
                err.print(f"{map}: its utility already follows the {moved['engine']} engine")
        data = utility_report(map, recompute=recompute)
    if as_json:
        emit(data)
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
    if not as_json:
        err.print(f"utility estimator: {data['estimator']}")
    if recompute:
        diff = data["max_relative_difference"]
        drift = data.get("drift")
        if drift is None:
            err.print(f"batch recompute vs stored incremental state: max relative difference {diff:.2e}")
        else:
            err.print(f"sampled estimator replayed vs stored state: max relative difference {diff:.2e}")
            err.print(
                f"stored estimates (the oldest made at {drift['oldest_estimate']} places, refresh bound "
                f"{drift['refresh_bound']} of {data['places']}) vs estimating every place today: "
                f"{drift['kept_identical']:.3f} of places keep the same ES+PS clusters, ES bins "
                f"{'identical' if drift['es_bins_identical'] else 'different'}, max relative PS change "
                f"{drift['max_relative_ps']:.2e} (queries estimate each place they read today; "
                "`--estimator sampled` again stores every place's estimate of today)"
            )
        if check and diff > 1e-6:
            raise typer.Exit(1)


# ------------------------------------------------------------------------------------------------ copy


@app.command()
def copy(
    src: Annotated[str, typer.Argument(help="Map to copy: a DuckDB file or an SQLAlchemy URL.")],
    dst: Annotated[
        str, typer.Argument(help="New map: a DuckDB path that does not exist, or an empty database.")
    ],
) -> None:
    """Copy a map losslessly between backends (DuckDB file <-> PostgreSQL), ids and utility sums included.

    A damaged map is copied as far as it reads: every place whose rows read whole, their utility
    recomputed over the places kept; the run then exits 1, saying how many places were left out.
    """
    from ..store.transfer import SalvageReport, copy_map

    with user_errors():
        report = copy_map(src, dst)
        if isinstance(report, SalvageReport):
            total = report.places_kept + report.places_left_out
            raise VprdbError(
                f"{src} is damaged: {report.damage}; copied the {report.places_kept} of its {total} places "
                f"that read whole into {dst} (their utility recomputed), {report.places_left_out} left out"
            )
    rows = ", ".join(f"{name} {n}" for name, n in report.rows.items())
    err.print(f"copied {src} -> {dst} at schema {report.revision} in {report.seconds:.1f} s ({rows})")


# --------------------------------------------------------------------------------------------- compact


@app.command()
def compact(
    map: MapArg,
    mode: Annotated[
        str,
        typer.Option(
            help=f"Selection whose kept clusters stay: {', '.join(UTILITY_MODES)}; vanilla (every "
            "cluster) with --max-keypoints."
        ),
    ] = QUERY_DEFAULTS.mode,
    top_x: Annotated[
        int | None, typer.Option(help="Clusters kept by ps / es+ps (default 10 / X'-1), as in query.")
    ] = None,
    max_keypoints: Annotated[
        int | None,
        typer.Option(
            help="Keep at most N keypoints a place: its strongest by detection score among those the "
            "mode keeps (--mode vanilla: among all)."
        ),
    ] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Count what would go; write nothing.")] = False,
    batch_size: Annotated[int, typer.Option(help="Places per transaction.")] = 64,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object on stdout.")] = False,
) -> None:
    """Delete, for good, each place's keypoints outside the clusters a selection mode keeps.

    The selection is the one `query --mode MODE` makes now; afterwards a vanilla query reads what an
    ES+PS query read before. `--max-keypoints N` also keeps no more than each place's N strongest (with
    `--mode vanilla`, of all its keypoints): for a map cut to half its keypoints or less, that keeps more
    of the recall than a smaller --top-x (`--mode vanilla --max-keypoints 1024` halves a map of XFeat's
    2048 keypoints a place). A killed run leaves each place whole or compacted; re-running
    it changes nothing. DuckDB does not shrink a file on delete (later ingests reuse the space): `vprdb
    copy MAP NEW.vprdb` writes a compact file.
    """
    from ..compaction import compact_map

    with user_errors(), progress_bar() as bar:
        tasks: list = []  # the bar appears with the first batch: none for a dry run or a compacted map

        def on_batch(done: int, total: int) -> None:
            if not tasks:
                tasks.append(bar.add_task(f"compact {mode}", total=total, rate=""))
            task = tasks[0]
            elapsed = bar.tasks[task].elapsed or 1e-9
            bar.update(task, completed=done, total=total, rate=f"{done / elapsed:.0f} places/s")

        report = compact_map(
            map,
            mode,
            top_x,
            max_keypoints=max_keypoints,
            dry_run=dry_run,
            batch_size=batch_size,
            progress=on_batch,
        )
    if as_json:
        emit(report.as_dict())
    verb = "would drop" if dry_run else "dropped"
    before, after = report.keypoints_before, report.keypoints_after
    err.print(
        f"{map} ({mode}, top X {'default' if top_x is None else top_x}"
        + (f", at most {max_keypoints} keypoints a place" if max_keypoints is not None else "")
        + f"): {report.places} places, "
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
    from ..store import upgrade_map

    with user_errors():
        before, after = upgrade_map(map)
    err.print(f"{map}: schema {before} -> {after}")
