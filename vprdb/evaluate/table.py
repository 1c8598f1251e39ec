"""Scoring collected traces into the rows of the paper's Table I (Recall@N, storage, time)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from .. import scoring
from ..config import PER_PLACE_MODES, SequenceSettings
from ..sequence import build_filter
from ..utility import UtilityView
from .collect import EvalConfig, QueryTrace
from .ground_truth import Correctness
from .precision import PrecisionRecall, precision_recall

TRUST_PRECISION = 0.99  # the precision whose confidence threshold eval prints

RECALL_AT = (1, 5, 10, 20)
SEQUENCE_MODES = PER_PLACE_MODES  # the fixed cluster list of 'clusters' has no per-place meaning to filter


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
    pr: PrecisionRecall | None = None  # over the top-1 confidences (global row: minus the distance)

    @property
    def trust_threshold(self) -> float | None:
        return self.pr.threshold_for(TRUST_PRECISION) if self.pr is not None else None

    def as_dict(self) -> dict:
        out = {
            "mode": self.mode,
            "matcher": self.matcher,
            **{f"recall@{n}": round(self.recall[n], 4) for n in RECALL_AT},
            "storage": round(self.storage, 4),
            "time": round(self.time, 4),
            "sequence": self.sequence,
        }
        if self.pr is not None:
            threshold = self.trust_threshold
            out["pr_auc"] = round(self.pr.average_precision, 4)
            out["recall@100p"] = round(self.pr.recall_at_full_precision, 4)
            out["threshold@99p"] = None if threshold is None else round(threshold, 6)
        if self.top_x is not None:
            out["top_x"] = self.top_x
        return out


def top1_pr(traces: Sequence[QueryTrace], correct: Sequence[np.ndarray]) -> PrecisionRecall:
    """Precision-recall of trusting each query's top-1 by its confidence (or score, where it has none)."""
    return precision_recall(
        np.array([t.trust for t in traces], float), np.array([bool(c[:1].any()) for c in correct])
    )


def recall_at(correct: list[np.ndarray]) -> dict[int, float]:
    """Fraction of queries with a correct place among the first N of their ranked list."""
    if not correct:
        return dict.fromkeys(RECALL_AT, 0.0)
    return {n: float(np.mean([c[:n].any() for c in correct])) for n in RECALL_AT}


def filter_traces(
    view: UtilityView,
    traces: Sequence[QueryTrace],
    settings: SequenceSettings,
    calibration: scoring.Calibration = scoring.NEUTRAL,
    aligned: bool = False,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Run the causal place filter over a query stream's shortlists, in stream order, as `vprdb query
    --sequence` does: once the track is trusted, only the candidates it finds plausible count, ranked
    anew among themselves; a frame whose single-frame answer stopped at a decisive candidate is ranked
    anew over all of them, as the sequence query verifies all (traces without inliers and distances are
    taken whole).

    Returns each frame's ranked answer (the filter's answer first, then the places of highest belief)
    and (Q,) the confidence of each answer (what `vprdb query --sequence` writes).
    """
    place_filter = build_filter(view.traverse_ids, view.seq_index, settings, aligned)
    out, confidences = [], []
    for trace in traces:
        rows = np.array([view.row[int(p)] for p in trace.place_ids], int)
        scores, frame_confidence = trace.scores, trace.confidence
        if trace.inliers is not None and trace.distances is not None:
            retrieval = np.argsort(trace.distances, kind="stable")
            keep = retrieval[place_filter.plausible(rows[retrieval])]
            if keep.size < rows.size or trace.verified is not None:
                inliers, distances = trace.inliers[keep], trace.distances[keep]
                kept = trace.kept[keep] if trace.kept is not None else None
                fused = scoring.fused_score(inliers, distances, calibration, n_ref=kept)
                order = keep[scoring.rank_order(fused)]
                rows, scores = rows[order], trace.scores[order]
                top = int(np.argmax(fused))
                frame_confidence = scoring.answer_confidence(
                    fused[top], inliers[top], calibration, n_ref=kept
                )
        step = place_filter.update(rows, scores, frame_answer=int(rows[0]))  # the frame's own top-1
        top = np.argsort(-place_filter.belief, kind="stable")[: max(RECALL_AT)]
        ranked = [step.answer, *[int(i) for i in top if i != step.answer]][: max(RECALL_AT)]
        out.append(view.place_ids[ranked])
        frame_confidence = 0.0 if np.isnan(frame_confidence) else frame_confidence
        agrees = place_filter.within_reach(step.answer, int(rows[0]))
        confidences.append(
            scoring.sequence_confidence(step.mass, frame_confidence, step.trusted == "sequence", agrees)
        )
    return out, np.array(confidences, float)


def storage_of(kept: np.ndarray, view: UtilityView, place_ids: np.ndarray, counts: np.ndarray) -> float:
    """Kept keypoints over all keypoints of the view's places, for (N, K) kept clusters of the view's
    rows and the per-cluster `counts` (P, K) of `place_ids` (P,): read after the view, these may hold
    places another writer committed since, which no query of the evaluation could retrieve."""
    known = np.array([p in view.row for p in place_ids], bool)
    place_ids, counts = np.asarray(place_ids)[known], np.asarray(counts)[known]
    total = counts.sum()
    if not total:
        return 1.0
    order = np.array([view.row[int(p)] for p in place_ids], int)
    return float((kept[order] * counts).sum() / total)


def table_rows(
    configs: Sequence[EvalConfig],
    global_correct: list[np.ndarray],
    queries: int,
    storage: Sequence[float],
    filtered: Mapping[tuple[str, str, int | None], FilteredAnswers] | None = None,
    global_traces: Sequence[QueryTrace] = (),
) -> tuple[list[EvalRow], list[EvalRow]]:
    """(table rows, sweep rows): the global row, then each config's row and, where `filtered` holds the
    sequence filter's answers for it, its +seq row."""
    filtered = filtered or {}
    global_pr = top1_pr(global_traces, global_correct) if global_traces else None
    rows = [EvalRow("global", "-", recall_at(global_correct), 1.0, 0.0, 0.0, pr=global_pr)]
    sweep: list[EvalRow] = []
    vanilla_s = {c.matcher: c.match_s for c in configs if c.mode == "vanilla" and c.top_x is None}
    for cfg, kept_share in zip(configs, storage, strict=True):
        base = vanilla_s.get(cfg.matcher) or cfg.match_s or 1.0
        row = EvalRow(
            cfg.mode,
            cfg.matcher,
            recall_at(cfg.correct),
            kept_share,
            cfg.match_s / base,
            cfg.match_s * 1e3 / queries,
            top_x=cfg.top_x,
            pr=top1_pr(cfg.traces, cfg.correct),
        )
        out = sweep if cfg.top_x is not None else rows
        out.append(row)
        if (cfg.matcher, cfg.mode, cfg.top_x) in filtered:
            recall, pr = filtered[(cfg.matcher, cfg.mode, cfg.top_x)].score()
            out.append(dataclasses.replace(row, recall=recall, sequence=True, pr=pr))
    return rows, sweep


@dataclass(frozen=True)
class SequenceRows:
    """Recall of the causal place filter run over a config's traces in stream order."""

    view: UtilityView
    judge: Correctness
    settings: SequenceSettings
    calibration: scoring.Calibration = scoring.NEUTRAL
    aligned: bool = False  # the map's traverses are (`MapSettings.aligned_traverses`)

    def answers(self, traces: Sequence[QueryTrace]) -> FilteredAnswers:
        """Each frame's filtered answer (ranked place ids), which of them are right, and its confidence."""
        answers, confidences = filter_traces(self.view, traces, self.settings, self.calibration, self.aligned)
        flags = [
            self.judge.flags(self.judge.target(t.name), ids) for t, ids in zip(traces, answers, strict=True)
        ]
        return FilteredAnswers(answers, flags, confidences)

    def score(self, traces: Sequence[QueryTrace]) -> tuple[dict[int, float], PrecisionRecall]:
        """Recall@N of the filtered answers, and precision-recall over their confidences."""
        return self.answers(traces).score()


@dataclass(frozen=True)
class FilteredAnswers:
    """The sequence filter's answers over a query stream, one entry a frame in stream order."""

    place_ids: list[np.ndarray]  # ranked, the filter's answer first
    flags: list[np.ndarray]  # which of them are right
    confidence: np.ndarray  # (Q,) what `vprdb query --sequence` writes

    def score(self) -> tuple[dict[int, float], PrecisionRecall]:
        """Recall@N of the answers, and precision-recall over their confidences."""
        right = np.array([bool(f[:1].any()) for f in self.flags])
        return recall_at(self.flags), precision_recall(self.confidence, right)
