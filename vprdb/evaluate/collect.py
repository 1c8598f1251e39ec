"""Collecting traces: every query retrieved once, then verified under every (matcher, mode)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..config import QuerySettings
from ..errors import VprdbError
from ..pipeline import Candidate, Localizer, prepare_frame
from ..sources import Frame
from ..types import LocalFeatures, MatchResult
from ..utility import DEFAULT_TOP_X, UtilityView, keypoint_mask, keypoint_weights
from .ground_truth import Correctness


@dataclass
class QueryTrace:
    """One query's ranked shortlist under one (matcher, mode), with the paper scores the filter consumes,
    the ranking scores it was sorted by, and the confidence of its top-1 (NaN for retrieval alone)."""

    name: str
    place_ids: np.ndarray
    scores: np.ndarray
    rank_scores: np.ndarray | None = None
    confidence: float = float("nan")
    inliers: np.ndarray | None = None  # (C,) in ranked order, what the sequence filter's pruning re-ranks
    distances: np.ndarray | None = None  # (C,) global distances, in ranked order
    kept: np.ndarray | None = None  # (C,) the candidates' kept keypoints, in ranked order
    verified: int | None = None  # how many candidates a single-frame query verified (None: all)

    @property
    def top_score(self) -> float:
        source = self.rank_scores if self.rank_scores is not None else self.scores
        return float(source[0]) if len(source) else float("nan")

    @property
    def trust(self) -> float:
        """What says how sure the top-1 is: its confidence, or its ranking score where it has none."""
        return self.top_score if np.isnan(self.confidence) else self.confidence


@dataclass
class EvalConfig:
    """One (matcher, mode[, top X]) of the table and what its queries gave."""

    mode: str
    matcher: str
    kept: np.ndarray  # (N, K) bool
    top_x: int | None = None
    weights: np.ndarray | None = None  # (N, K) a soft mode's cluster weights of inliers
    correct: list[np.ndarray] = field(default_factory=list)
    match_s: float = 0.0
    traces: list[QueryTrace] = field(default_factory=list)


def default_consistent_clusters(view: UtilityView, top_x: int = DEFAULT_TOP_X) -> tuple[int, ...]:
    """The Cluster Consistency baseline's one cluster set for all places: top X by map-mean PS utility."""
    present = np.where(view.presence, view.ps_of(np.arange(len(view))), np.nan)
    counted = np.isfinite(present).sum(axis=0)
    total = np.nansum(present, axis=0)
    # a cluster no place has a PS value for ranks last (and numpy warns nothing on stderr for it)
    mean_ps = np.where(counted > 0, total / np.maximum(counted, 1), -np.inf)
    return tuple(int(k) for k in np.argsort(-mean_ps, kind="stable")[:top_x])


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


def _kept(
    refs: dict[int, tuple[LocalFeatures, np.ndarray]], cfg: EvalConfig, row: dict[int, int]
) -> tuple[dict[int, LocalFeatures], dict[int, np.ndarray] | None]:
    """Each candidate's keypoints restricted to the clusters a mode keeps, and a soft mode's weights."""
    kept, weights = {}, {}
    for pid, (feats, clusters) in refs.items():
        mask = keypoint_mask(cfg.kept[row[pid]], clusters)
        kept[pid] = feats.subset(mask)
        if cfg.weights is not None:
            weights[pid] = keypoint_weights(cfg.weights[row[pid]], clusters[mask])
    return kept, (weights if cfg.weights is not None else None)


def plan_configs(
    view: UtilityView,
    matchers: Sequence[str],
    modes: Sequence[str],
    *,
    clusters: tuple[int, ...] = (),
    sweep: Sequence[int] = (),
    num_clusters: int,
    soft_power: float = QuerySettings.soft_power,
) -> list[EvalConfig]:
    """Every (matcher, mode) of the table, then the sweep's (matcher, mode, X), with their kept clusters
    (and a soft mode's cluster weights)."""
    consistent = clusters or default_consistent_clusters(view)
    every = np.arange(len(view))
    configs = [
        EvalConfig(
            mode,
            m,
            view.kept_masks(mode, clusters=consistent if mode == "clusters" else ()),
            weights=view.weights(every, mode, soft_power),
        )
        for m in matchers
        for mode in modes
    ]
    configs += [
        EvalConfig(mode, m, view.kept_masks(mode, top_x=x), top_x=x)
        for m in matchers
        for mode in sweep_modes(modes, sweep, num_clusters)
        for x in sweep
    ]
    return configs


@dataclass
class Collected:
    """What the query pass gives besides the configs' own traces."""

    global_correct: list[np.ndarray] = field(default_factory=list)
    global_traces: list[QueryTrace] = field(default_factory=list)  # rank score: minus the global distance
    queries: int = 0
    skipped: list[str] = field(default_factory=list)


def ranked_as_queried(
    localizer: Localizer, candidates: list[Candidate]
) -> tuple[list[Candidate], int | None]:
    """A fully verified shortlist ranked as `vprdb query` answers a single frame, and how many of it the
    query verified (None: all). Where the query stops at a decisive candidate, the candidates it would
    not have verified follow the ranked ones in retrieval order, so Recall@N still reads the shortlist;
    the query's answer is the first `count` (what its confidence is read from)."""
    retrieval = sorted(range(len(candidates)), key=lambda j: candidates[j].global_distance)
    count = localizer.verified_count([candidates[j] for j in retrieval])
    if count >= len(candidates):
        return localizer.rank(candidates), None
    verified = [candidates[j] for j in retrieval[:count]]
    rest = [candidates[j] for j in retrieval[count:]]
    ranked = localizer.rank(verified, localizer.unverified_stand_ins(verified, rest))
    return ranked + rest, count


def collect(
    localizer: Localizer,
    frames: Iterable[Frame],
    judge: Correctness,
    configs: Sequence[EvalConfig],
    matchers: Mapping[str, object],
    progress: Callable[[int], None] | None = None,
) -> Collected:
    """Encode and retrieve each query once; verify its shortlist under every config into the configs.

    Configs that match the same keypoints with the same matcher (a soft mode and its hard cut) share one
    matching, each charged its time.
    """
    store, view = localizer.store, localizer.view
    out = Collected()
    for frame in frames:
        target = judge.target(frame.name)
        if target is None:
            out.skipped.append(f"{frame.name}: not in the ground truth")
            continue
        try:
            image, _ = prepare_frame(frame, store.settings)
        except VprdbError as exc:
            out.skipped.append(str(exc))
            continue
        description, features, _ = localizer.observe(image)
        ids, dists = localizer.shortlist(description)
        out.global_correct.append(judge.flags(target, ids))
        out.global_traces.append(
            QueryTrace(frame.name, np.asarray(ids), -np.asarray(dists), -np.asarray(dists))
        )
        refs = store.keypoints([int(i) for i in ids], None)
        rows = view.row.rows(ids)
        matched: dict[tuple[str, bytes], tuple[list[MatchResult], float]] = {}
        for cfg in configs:
            kept_refs, weights = _kept(refs, cfg, view.row)
            key = (cfg.matcher, cfg.kept[rows].tobytes())
            if key not in matched:
                t0 = time.perf_counter()
                results = localizer.match(features, ids, kept_refs, matchers[cfg.matcher])
                matched[key] = results, time.perf_counter() - t0
            results, seconds = matched[key]
            cfg.match_s += seconds
            candidates = localizer.candidates(features, ids, dists, kept_refs, results, weights)
            ranked, verified = ranked_as_queried(localizer, candidates)
            ranked_ids = [c.place_id for c in ranked]
            cfg.correct.append(judge.flags(target, ranked_ids))
            cfg.traces.append(
                QueryTrace(
                    frame.name,
                    np.array(ranked_ids),
                    np.array([c.paper_score for c in ranked]),
                    np.array([c.score for c in ranked]),
                    localizer.confidence(ranked[:verified]),
                    np.array([c.evidence for c in ranked]),
                    np.array([c.global_distance for c in ranked]),
                    np.array([c.kept_keypoints for c in ranked]),
                    verified,
                )
            )
        out.queries += 1
        if progress:
            progress(out.queries)
    return out
