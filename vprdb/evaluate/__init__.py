"""The paper's evaluation: Recall@N, storage and matching time per selection mode and matcher (Table I).

Every query is encoded once and retrieved once; each (matcher, mode) then matches the query against the
same candidates' kept keypoints, so rows differ only in what the utility keeps. `collect` gathers the
traces, `table` scores them, `outputs` writes them.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import TABLE_MODES, QuerySettings, SequenceSettings, parse_top_x_values
from ..errors import VprdbError
from ..models import compatible_matchers
from ..pipeline import Localizer, build_matcher
from ..sources import Frame, open_source
from ..store import MapStore
from .collect import QueryTrace, collect, plan_configs, sweep_modes
from .failures import FailureReport, worst_queries, write_failure_report
from .ground_truth import Correctness, GroundTruth, default_tolerance, load_ground_truth
from .outputs import plot_pr, plot_recall, plot_sweep, write_csv, write_per_query
from .precision import PrecisionRecall, first_correct_rank, precision_recall, recall_curve
from .table import (
    RECALL_AT,
    SEQUENCE_MODES,
    EvalRow,
    FilteredAnswers,
    SequenceRows,
    filter_traces,
    recall_at,
    storage_of,
    table_rows,
)


@dataclass
class EvalReport:
    rows: list[EvalRow]
    sweep: list[EvalRow] = field(default_factory=list)
    traces: dict[tuple[str, str, int | None], list[QueryTrace]] = field(default_factory=dict)
    queries: int = 0
    skipped: list[str] = field(default_factory=list)
    seconds: float = 0.0
    # per (matcher, mode, top X), ("-", "global", None) included: each query's flags down its ranked list
    correct: dict[tuple[str, str, int | None], list[np.ndarray]] = field(default_factory=dict)
    places: dict[int, tuple[str, int]] = field(default_factory=dict)  # answered place -> (traverse, index)
    strips: list[Path] = field(default_factory=list)  # what --report wrote
    # per (matcher, mode, top X) of a +seq row: the filter's answers, frame by frame
    filtered: dict[tuple[str, str, int | None], FilteredAnswers] = field(default_factory=dict)


def evaluate(
    store: MapStore,
    frames: Iterable[Frame],
    gt: GroundTruth,
    *,
    tolerance: float,
    matchers: Sequence[str] | None = None,
    modes: Sequence[str] = TABLE_MODES,
    top_c: int = QuerySettings.top_c,
    clusters: tuple[int, ...] = (),
    reference_traverse: str | None = None,
    sweep: Sequence[int] = (),
    sequence: SequenceSettings | None = None,
    estimator: str | None = None,
    threads: int = QuerySettings.threads,
    scoring: str = QuerySettings.scoring,
    soft_power: float = QuerySettings.soft_power,
    decisive_z: float | None = QuerySettings.decisive_z,
    progress: Callable[[int], None] | None = None,
) -> EvalReport:
    """Run every query once through retrieval and every (matcher, mode) through verification.

    `sweep` lists top-X values to run the PS and ES+PS modes among `modes` with (the paper's Fig. 4);
    `soft_power` is the soft modes' exponent on PS utility; `decisive_z` the single-frame stop at a
    decisive candidate (None: every candidate verified), which the single-frame rows follow.
    """
    start = time.perf_counter()
    query = QuerySettings(  # its matcher's verifier is the one the ranking's calibration must fit
        mode="vanilla",
        top_c=top_c,
        threads=threads,
        scoring=scoring,
        soft_power=soft_power,
        estimator=estimator,
        decisive_z=decisive_z,
    )
    localizer = Localizer(store, query)
    try:
        judge = Correctness(store, gt, tolerance, reference_traverse)
        names = list(matchers or [store.settings.matcher])
        matcher_objs = {m: build_matcher(m, store.settings, estimator) for m in names}
        view = localizer.view
        configs = plan_configs(
            view,
            names,
            modes,
            clusters=clusters,
            sweep=sweep,
            num_clusters=store.settings.num_clusters,
            soft_power=soft_power,
        )
        collected = collect(localizer, frames, judge, configs, matcher_objs, progress)
    finally:
        localizer.close()
    if collected.queries == 0:
        raise VprdbError("no query frame matched the ground truth (check the file names in query_image)")
    place_ids, counts = store.keypoint_counts()
    filtering = (
        SequenceRows(view, judge, sequence, localizer.calibration, store.settings.aligned_traverses)
        if sequence is not None
        else None
    )
    filtered = {
        (c.matcher, c.mode, c.top_x): filtering.answers(c.traces)
        for c in configs
        if filtering is not None and c.mode in SEQUENCE_MODES
    }
    rows, sweep_rows = table_rows(
        configs,
        collected.global_correct,
        collected.queries,
        [storage_of(c.kept, view, place_ids, counts) for c in configs],
        filtered,
        collected.global_traces,
    )
    traces = {(c.matcher, c.mode, c.top_x): c.traces for c in configs}
    correct = {(c.matcher, c.mode, c.top_x): c.correct for c in configs}
    traces[("-", "global", None)] = collected.global_traces
    correct[("-", "global", None)] = collected.global_correct
    return EvalReport(
        rows,
        sweep_rows,
        traces,
        collected.queries,
        collected.skipped,
        time.perf_counter() - start,
        correct,
        _answer_places(store, traces, filtered),
        filtered=filtered,
    )


def _answer_places(store: MapStore, traces, filtered) -> dict[int, tuple[str, int]]:
    """(traverse, sequence index) of every place some query's top-1 names (single frame or filtered),
    for the per-query CSV."""
    rows = store.utility_rows(slices=False)
    names = {t.id: t.name for t in store.traverses()}
    row = {int(p): i for i, p in enumerate(rows.place_ids)}
    answered = {int(t.place_ids[0]) for ts in traces.values() for t in ts if len(t.place_ids)}
    answered |= {int(ids[0]) for f in filtered.values() for ids in f.place_ids if len(ids)}
    return {p: (names[int(rows.traverse_ids[row[p]])], int(rows.seq_index[row[p]])) for p in answered}


def evaluate_source(
    target: str,
    query_source: str,
    gt_path: str | Path | None,
    *,
    fmt: str = "auto",
    tolerance: float | None = None,
    matchers: Sequence[str] = (),
    every: int = 1,
    reverse: bool = False,
    sweep: str = "",
    sweep_all: bool = False,
    progress: Callable[[int, int], None] | None = None,
    report: FailureReport | None = None,
    **options,
) -> tuple[EvalReport, float]:
    """`vprdb eval`: open the map read-only, read the ground truth and the queries, evaluate.

    `gt_path` None reads the ground truth from the query layout (`fmt`, see `load_ground_truth`);
    `tolerance` None takes the ground truth's default; `matchers` ['all'] means every shipped matcher
    that accepts the map's descriptors; `sweep` is the --sweep-x text (all of 1..K when `sweep_all` and
    empty); `report` asks for the strips of the worst queries (`write_failure_report`); `options` go to
    `evaluate`. Returns the report and the tolerance used.
    """
    report_mode = report.pick_mode(options.get("modes", TABLE_MODES)) if report is not None else None
    with MapStore.open(target, readonly=True) as store:
        truth = load_ground_truth(gt_path, query_source, fmt)
        tol = tolerance if tolerance is not None else default_tolerance(truth, store.settings)
        names = list(matchers)
        if names == ["all"]:
            names = compatible_matchers(store.settings.extractor)
        frames = list(open_source(query_source, every=every))
        if reverse:
            frames.reverse()
        result = evaluate(
            store,
            frames,
            truth,
            tolerance=tol,
            matchers=names or None,
            sweep=parse_top_x_values(sweep, store.settings.num_clusters, sweep_all),
            progress=(lambda n: progress(n, len(frames))) if progress else None,
            **options,
        )
        if report is not None:
            settings = QuerySettings(
                mode=report_mode,
                matcher=names[0] if names else None,
                estimator=options.get("estimator"),
                top_c=options.get("top_c", QuerySettings.top_c),
                scoring=options.get("scoring", QuerySettings.scoring),
                soft_power=options.get("soft_power", QuerySettings.soft_power),
            )
            key = (settings.matcher or store.settings.matcher, report_mode, None)
            judge = Correctness(store, truth, tol, options.get("reference_traverse"))
            result.strips = write_failure_report(
                store, frames, judge, result.traces[key], result.correct[key], settings, report
            )
    return result, tol


__all__ = [
    "RECALL_AT",
    "Correctness",
    "EvalReport",
    "EvalRow",
    "FailureReport",
    "PrecisionRecall",
    "GroundTruth",
    "QueryTrace",
    "default_tolerance",
    "evaluate",
    "evaluate_source",
    "filter_traces",
    "first_correct_rank",
    "load_ground_truth",
    "plot_pr",
    "plot_recall",
    "plot_sweep",
    "precision_recall",
    "recall_curve",
    "recall_at",
    "sweep_modes",
    "worst_queries",
    "write_failure_report",
    "write_csv",
    "write_per_query",
]
