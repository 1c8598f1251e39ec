"""The paper's evaluation: Recall@N, storage and matching time per selection mode and matcher (Table I).

Every query is encoded once and retrieved once; each (matcher, mode) then matches the query against the
same candidates' kept keypoints, so rows differ only in what the utility keeps.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import utility
from .config import QuerySettings, SequenceSettings
from .errors import VprdbError
from .pipeline import Localizer, build_matcher, prepare_frame, rerank
from .sequence import PlaceFilter
from .sources import Frame
from .store import MapStore
from .types import LocalFeatures
from .utility import UtilityView

RECALL_AT = (1, 5, 10, 20)
MODES = ("vanilla", "clusters", "es", "ps", "es+ps")
SEQUENCE_MODES = ("vanilla", "es", "ps", "es+ps")


@dataclass(frozen=True)
class GroundTruth:
    """Per query file name: the correct reference sequence index ('index') or position ('metric')."""

    kind: str
    targets: dict[str, np.ndarray]

    def target(self, name: str) -> np.ndarray | None:
        return self.targets.get(name) if name in self.targets else self.targets.get(Path(name).name)


def load_ground_truth(path: str | Path) -> GroundTruth:
    """Read a GT CSV (query_image + reference_index | x,y | lat,lon) or a HEAPUtil .mat dbStruct."""
    path = Path(path)
    if not path.is_file():
        raise VprdbError(f"{path}: ground-truth file not found")
    if path.suffix.lower() == ".mat":
        from .sources import open_source

        frames = list(open_source(str(path), mat_part="query"))
        return GroundTruth("metric", {Path(f.name).name: np.array([f.x, f.y], float) for f in frames})
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        cols = set(reader.fieldnames or [])
        if "query_image" not in cols:
            raise VprdbError(
                f"{path}: ground truth needs a 'query_image' column (has: {', '.join(sorted(cols))})"
            )
        rows = list(reader)
    if "reference_index" in cols:
        return GroundTruth(
            "index", {Path(r["query_image"]).name: np.array(int(r["reference_index"])) for r in rows}
        )
    if {"x", "y"} <= cols:
        return GroundTruth(
            "metric", {Path(r["query_image"]).name: np.array([float(r["x"]), float(r["y"])]) for r in rows}
        )
    if {"lat", "lon"} <= cols:
        return GroundTruth(
            "latlon",
            {Path(r["query_image"]).name: np.array([float(r["lat"]), float(r["lon"])]) for r in rows},
        )
    raise VprdbError(f"{path}: ground truth needs 'reference_index', 'x,y' or 'lat,lon' columns")


@dataclass
class EvalRow:
    mode: str
    matcher: str
    recall: dict[int, float]
    storage: float
    time: float
    match_ms: float
    sequence: bool = False
    top_x: int | None = None

    def as_dict(self) -> dict:
        out = {
            "mode": self.mode,
            "matcher": self.matcher,
            **{f"recall@{n}": round(self.recall[n], 4) for n in RECALL_AT},
            "storage": round(self.storage, 4),
            "time": round(self.time, 4),
            "sequence": self.sequence,
        }
        if self.top_x is not None:
            out["top_x"] = self.top_x
        return out


@dataclass
class QueryTrace:
    """One query's reranked shortlist under one (matcher, mode): what the sequence filter consumes."""

    name: str
    place_ids: np.ndarray
    scores: np.ndarray


@dataclass
class EvalReport:
    rows: list[EvalRow]
    sweep: list[EvalRow] = field(default_factory=list)
    traces: dict[tuple[str, str, int | None], list[QueryTrace]] = field(default_factory=dict)
    queries: int = 0
    skipped: list[str] = field(default_factory=list)
    seconds: float = 0.0


class Correctness:
    """Decides whether a map place is a correct answer for a query's ground truth."""

    def __init__(self, store: MapStore, gt: GroundTruth, tolerance: float, reference_traverse: str | None):
        rows = store.utility_rows(slices=False)
        self.row = {int(p): i for i, p in enumerate(rows.place_ids)}
        self.seq = rows.seq_index
        self.positions = rows.positions
        self.gt = gt
        self.tolerance = tolerance
        traverses = store.traverses()
        if gt.kind == "index":
            name = reference_traverse or traverses[0].name
            match = [t for t in traverses if t.name == name]
            if not match:
                raise VprdbError(f"{store.target}: no traverse named {name!r}")
            self.in_reference = rows.traverse_ids == match[0].id
        if gt.kind == "latlon":
            from .geo import latlon_to_local

            origin = store.geo_origin()
            if origin is None:
                raise VprdbError(f"{store.target}: lat/lon ground truth needs a map with GPS positions")
            self.gt = GroundTruth(
                "metric", {k: np.array(latlon_to_local(v[0], v[1], origin)) for k, v in gt.targets.items()}
            )

    def flags(self, target: np.ndarray, place_ids: Sequence[int]) -> np.ndarray:
        idx = np.array([self.row[int(p)] for p in place_ids], int)
        if self.gt.kind == "index":
            return self.in_reference[idx] & (np.abs(self.seq[idx] - int(target)) <= self.tolerance)
        return np.linalg.norm(self.positions[idx] - target, axis=1) <= self.tolerance


def recall_at(correct: list[np.ndarray]) -> dict[int, float]:
    """Fraction of queries with a correct place among the first N of their ranked list."""
    if not correct:
        return dict.fromkeys(RECALL_AT, 0.0)
    return {n: float(np.mean([c[:n].any() for c in correct])) for n in RECALL_AT}


def default_consistent_clusters(localizer: Localizer, top_x: int = 10) -> tuple[int, ...]:
    """The Cluster Consistency baseline's one cluster set for all places: top X by map-mean PS utility."""
    mean_ps = np.nanmean(np.where(localizer.view.presence, localizer.view.ps, np.nan), axis=0)
    mean_ps = np.nan_to_num(mean_ps, nan=-np.inf)
    return tuple(int(k) for k in np.argsort(-mean_ps, kind="stable")[:top_x])


@dataclass
class _Config:
    mode: str
    matcher: str
    kept: np.ndarray  # (N, K) bool
    top_x: int | None = None
    correct: list[np.ndarray] = field(default_factory=list)
    match_s: float = 0.0
    traces: list[QueryTrace] = field(default_factory=list)


def evaluate(
    store: MapStore,
    frames: Iterable[Frame],
    gt: GroundTruth,
    *,
    tolerance: float,
    matchers: Sequence[str] | None = None,
    modes: Sequence[str] = MODES,
    top_c: int = 20,
    clusters: tuple[int, ...] = (),
    reference_traverse: str | None = None,
    sweep: Sequence[int] = (),
    sequence: SequenceSettings | None = None,
    estimator: str | None = None,
    threads: int = 2,
    progress: Callable[[int], None] | None = None,
) -> EvalReport:
    """Run every query once through retrieval and every (matcher, mode) through verification.

    `sweep` lists top-X values to run the PS and ES+PS modes among `modes` with (the paper's Fig. 4).
    """
    start = time.perf_counter()
    localizer = Localizer(store, QuerySettings(mode="vanilla", top_c=top_c, threads=threads))
    judge = Correctness(store, gt, tolerance, reference_traverse)
    matcher_names = list(matchers or [store.settings.matcher])
    matcher_objs = {m: build_matcher(m, store.settings, estimator) for m in matcher_names}
    view = localizer.view
    consistent = clusters or default_consistent_clusters(localizer)
    configs = [
        _Config(mode, m, view.kept_masks(mode, clusters=consistent if mode == "clusters" else ()))
        for m in matcher_names
        for mode in modes
    ]
    configs += [
        _Config(mode, m, view.kept_masks(mode, top_x=x), top_x=x)
        for m in matcher_names
        for mode in sweep_modes(modes, sweep, store.settings.num_clusters)
        for x in sweep
    ]
    global_correct: list[np.ndarray] = []
    report = EvalReport(rows=[])
    for frame in frames:
        target = gt.target(frame.name)
        if target is None:
            report.skipped.append(f"{frame.name}: not in the ground truth")
            continue
        try:
            image, _ = prepare_frame(frame, store.settings)
        except VprdbError as exc:
            report.skipped.append(str(exc))
            continue
        description, features, _ = localizer.observe(image)
        ids, dists = localizer.shortlist(description)
        global_correct.append(judge.flags(target, ids))
        refs = store.keypoints([int(i) for i in ids], None)
        for cfg in configs:
            kept_refs = _kept(refs, cfg.kept, view.row)
            t0 = time.perf_counter()
            candidates, _ = localizer.verify(features, ids, dists, kept_refs, matcher_objs[cfg.matcher])
            cfg.match_s += time.perf_counter() - t0
            ranked = rerank(candidates)
            ranked_ids = [c.place_id for c in ranked]
            cfg.correct.append(judge.flags(target, ranked_ids))
            cfg.traces.append(
                QueryTrace(frame.name, np.array(ranked_ids), np.array([c.score for c in ranked]))
            )
        report.queries += 1
        if progress:
            progress(report.queries)
    localizer.close()
    if report.queries == 0:
        raise VprdbError("no query frame matched the ground truth (check the file names in query_image)")

    place_ids, counts = store.keypoint_counts()
    order = np.array([view.row[int(p)] for p in place_ids], int)
    total = counts.sum()
    vanilla_s = {c.matcher: c.match_s for c in configs if c.mode == "vanilla" and c.top_x is None}
    report.rows.append(EvalRow("global", "-", recall_at(global_correct), 1.0, 0.0, 0.0))
    for cfg in configs:
        kept_kps = (cfg.kept[order] * counts).sum() if total else 0
        base = vanilla_s.get(cfg.matcher) or cfg.match_s or 1.0
        row = EvalRow(
            cfg.mode,
            cfg.matcher,
            recall_at(cfg.correct),
            float(kept_kps / total) if total else 1.0,
            cfg.match_s / base,
            cfg.match_s * 1e3 / report.queries,
            top_x=cfg.top_x,
        )
        (report.sweep if cfg.top_x is not None else report.rows).append(row)
        report.traces[(cfg.matcher, cfg.mode, cfg.top_x)] = cfg.traces
        if sequence is not None and cfg.mode in SEQUENCE_MODES:
            seq_correct = [
                judge.flags(gt.target(t.name), ids)
                for t, ids in zip(cfg.traces, filter_traces(view, cfg.traces, sequence), strict=True)
            ]
            seq_row = EvalRow(
                cfg.mode,
                cfg.matcher,
                recall_at(seq_correct),
                row.storage,
                row.time,
                row.match_ms,
                sequence=True,
                top_x=cfg.top_x,
            )
            (report.sweep if cfg.top_x is not None else report.rows).append(seq_row)
    report.seconds = time.perf_counter() - start
    return report


def sweep_modes(modes: Sequence[str], sweep: Sequence[int], num_clusters: int) -> list[str]:
    """The modes a top-X sweep runs: PS and ES+PS where asked for; refuses X outside 1..K."""
    if not sweep:
        return []
    bad = [x for x in sweep if not 1 <= x <= num_clusters]
    if bad:
        raise VprdbError(f"top-X sweep values must lie in 1..{num_clusters} (got {bad[0]})")
    chosen = [m for m in ("ps", "es+ps") if m in modes]
    if not chosen:
        raise VprdbError("the top-X sweep needs ps or es+ps among the modes")
    return chosen


def filter_traces(
    view: UtilityView, traces: Sequence[QueryTrace], settings: SequenceSettings
) -> list[np.ndarray]:
    """Run the causal place filter over a query stream's shortlists, in stream order.

    Each frame's ranked answer: the filter's answer first, then the places of highest belief.
    """
    place_filter = PlaceFilter(view.traverse_ids, view.seq_index, settings)
    out = []
    for trace in traces:
        rows = np.array([view.row[int(p)] for p in trace.place_ids], int)
        step = place_filter.update(rows, trace.scores)
        top = np.argsort(-place_filter.belief, kind="stable")[: max(RECALL_AT)]
        ranked = [step.answer, *[int(i) for i in top if i != step.answer]][: max(RECALL_AT)]
        out.append(view.place_ids[ranked])
    return out


def _kept(
    refs: dict[int, tuple[LocalFeatures, np.ndarray]], kept: np.ndarray, row: dict[int, int]
) -> dict[int, LocalFeatures]:
    """Each candidate's keypoints restricted to the clusters a mode keeps."""
    return {
        pid: feats.subset(utility.keypoint_mask(kept[row[pid]], clusters))
        for pid, (feats, clusters) in refs.items()
    }


def write_csv(rows: Sequence[EvalRow], path: str | Path) -> None:
    dicts = [r.as_dict() for r in rows]
    keys = list(dict.fromkeys(k for d in dicts for k in d))
    with Path(path).open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        writer.writerows(dicts)


def plot_sweep(rows: Sequence[EvalRow], path: str | Path) -> None:
    """Recall@1 against top X for PS and ES+PS, with storage on a second axis (the paper's Fig. 4 shape)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    ax2 = ax.twinx()
    for (mode, matcher), style in zip(
        sorted({(r.mode, r.matcher) for r in rows}), ["-o", "-s", "-^", "-v"] * 4, strict=False
    ):
        sel = sorted((r for r in rows if (r.mode, r.matcher) == (mode, matcher)), key=lambda r: r.top_x)
        xs = [r.top_x for r in sel]
        ax.plot(xs, [100 * r.recall[1] for r in sel], style, label=f"{mode} {matcher} R@1")
        ax2.plot(xs, [r.storage for r in sel], style, alpha=0.35, label=f"{mode} storage")
    ax.set_xlabel("top X clusters kept")
    ax.set_ylabel("Recall@1 (%)")
    ax2.set_ylabel("storage (kept / all descriptors)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
