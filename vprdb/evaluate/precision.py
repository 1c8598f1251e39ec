"""When to trust an answer: precision-recall over each query's top-1 score, and the Recall@N curve.

Pure numpy. A query is accepted when its top-1 score reaches the threshold and is a true positive when
that top-1 is correct; recall counts true positives over all queries (so at the lowest threshold it is
Recall@1, the loop-closure convention of the VPR literature). Tied scores are accepted together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PrecisionRecall:
    """One point per distinct score, from the highest threshold down."""

    thresholds: np.ndarray  # (T,) descending
    precision: np.ndarray  # (T,)
    recall: np.ndarray  # (T,)

    @property
    def average_precision(self) -> float:
        """Area under the step curve: sum over thresholds of (recall gained) x precision there."""
        if not len(self.recall):
            return 0.0
        gained = np.diff(np.concatenate([[0.0], self.recall]))
        return float(np.sum(gained * self.precision))

    @property
    def recall_at_full_precision(self) -> float:
        """The most recall any threshold reaches with no wrong answer accepted (0 when none)."""
        ok = self.precision >= 1.0
        return float(self.recall[ok].max()) if ok.any() else 0.0

    def threshold_for(self, precision: float) -> float | None:
        """The lowest threshold whose accepted answers reach `precision` (None when none does)."""
        ok = self.precision >= precision
        return float(self.thresholds[ok].min()) if ok.any() else None


def precision_recall(scores: np.ndarray, correct: np.ndarray) -> PrecisionRecall:
    """Precision and recall of accepting the queries whose top-1 score is >= each distinct score.

    `scores` (Q,) top-1 scores, higher is surer (NaN never accepted); `correct` (Q,) whether each top-1
    is right.
    """
    scores = np.asarray(scores, float)
    correct = np.asarray(correct, bool)
    if scores.shape != correct.shape:
        raise ValueError(f"scores {scores.shape} and correct {correct.shape} differ in shape")
    total = len(scores)
    keep = ~np.isnan(scores)
    s, c = scores[keep], correct[keep]
    order = np.argsort(-s, kind="stable")
    s, c = s[order], c[order]
    tp, accepted = np.cumsum(c), np.arange(1, len(s) + 1)
    last = np.r_[np.flatnonzero(np.diff(s) != 0), len(s) - 1] if len(s) else np.array([], int)
    return PrecisionRecall(
        thresholds=s[last],
        precision=tp[last] / accepted[last],
        recall=tp[last] / max(total, 1),
    )


def recall_curve(correct: list[np.ndarray], max_n: int | None = None) -> np.ndarray:
    """Recall@N for N = 1..max_n (default: the longest ranked list): (max_n,) fractions of queries."""
    if not correct:
        return np.zeros(max_n or 0)
    n = max_n or max(len(c) for c in correct)
    hits = np.zeros((len(correct), n), bool)
    for i, c in enumerate(correct):
        first = np.flatnonzero(np.asarray(c, bool)[:n])
        if len(first):
            hits[i, first[0] :] = True
    return hits.mean(axis=0)


def first_correct_rank(correct: np.ndarray) -> int | None:
    """1-based rank of the first correct candidate, or None when none is."""
    hit = np.flatnonzero(np.asarray(correct, bool))
    return int(hit[0]) + 1 if len(hit) else None
