"""How a verified shortlist is ranked: the paper's score, and the fusion of global and local evidence.

Pure numpy, no I/O. One query's shortlist of C candidates arrives in global retrieval order: inliers (C,),
kept reference keypoints (C,), global L2 distances (C,), and the query's keypoint count.

The paper ranks by inliers / (query keypoints + kept keypoints) alone, so a shortlist whose wrong places
verify as well as the right one (repetitive texture, tiny frames) throws a correct global ranking away.
The fused score puts both signals on the scale of a null that needs no labels: most of the C shortlisted
places are wrong, so the shortlist is the query's own sample of wrong-place values.

- local: z of log(1 + inliers) against the shortlist's median, in its robust spread, the spread never
  below that of the map's own wrong pairs (`Calibration.spread`): where wrong places verify noisily, a
  few extra inliers are not decisive;
- global: z of the distance below the shortlist's median, in the shortlist's robust spread;
- fused = gate * local_weight * local + global, where the gate in [0, 1] says how far the shortlist's
  best verification rises above what the map's own wrong pairs reach by chance (their median, in their
  spread): a shortlist that verifies no better than wrong places do keeps its global order.

Flat verification leaves the global order standing; one decisive verification overrides it. The map
contributes only its wrong pairs: its positive pairs are same-condition (day against day) and overstate
the evidence a query sees, and places just beyond 2P on a dense traverse still overlap in view, so the
wrong pairs are random places far away (see `vprdb.pipeline.calibration`). On the GardensPoint, Nordland
and synthetic traces the gate never closed on a correct answer (R@1 within 0.5 of the ungated score).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

MAD_TO_STD = 1.4826


@dataclass(frozen=True)
class ScoringConf:
    """Settings of the fused score; `local_weight` was chosen on GardensPoint day_right -> night_right."""

    local_weight: float = 3.0  # local z units per global z unit
    floor_quantile: float = 0.95  # quantile of the wrong pairs' log(1 + inliers) reported as their floor
    min_spread: float = 0.15  # lower bound of any spread of log(1 + inliers)
    # confidence = sigmoid(a * fused top-1 + b * verified z of its inliers + c), fitted by logistic
    # regression on GardensPoint day_right -> night_right (200 queries); see docs/scoring.md
    confidence_weights: tuple[float, float, float] = (0.152, 0.198, -1.361)


default_conf = ScoringConf()


@dataclass(frozen=True)
class Calibration:
    """A map's wrong-pair noise of verification, measured on its own places.

    level: the wrong pairs' median log(1 + inliers), where the gate starts to open; spread: their robust
    std, the unit of the gate and the lower bound of the local unit; floor: their `floor_quantile`, what
    verification reaches by chance (for people); pairs: how many wrong pairs were verified (0: no
    evidence, the shortlist is the only null).
    """

    level: float
    spread: float
    floor: float
    pairs: int

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, float | str]) -> Calibration:
        return cls(
            float(values["level"]), float(values["spread"]), float(values["floor"]), int(values["pairs"])
        )


NEUTRAL = Calibration(level=0.0, spread=default_conf.min_spread, floor=0.0, pairs=0)


def paper_score(inliers: np.ndarray, n_query: int, n_ref: np.ndarray) -> np.ndarray:
    """(C,) HEAPUtil's score: inliers / (query keypoints + kept candidate keypoints); 0 where both are 0."""
    inliers = np.asarray(inliers, np.float64)
    total = float(n_query) + np.asarray(n_ref, np.float64)
    return np.divide(inliers, total, out=np.zeros_like(inliers), where=total > 0)


def robust_std(values: np.ndarray) -> float:
    """Median absolute deviation scaled to a normal's std; 0 for no values."""
    values = np.asarray(values, np.float64)
    return float(MAD_TO_STD * np.median(np.abs(values - np.median(values)))) if values.size else 0.0


def calibrate(wrong_pair_inliers: np.ndarray, conf: ScoringConf = default_conf) -> Calibration:
    """The map's calibration from the inliers (M,) of M verified wrong pairs; none: `NEUTRAL`."""
    values = np.log1p(np.asarray(wrong_pair_inliers, np.float64))
    if values.size == 0:
        return NEUTRAL
    return Calibration(
        level=float(np.median(values)),
        spread=max(robust_std(values), conf.min_spread),
        floor=float(np.quantile(values, conf.floor_quantile)),
        pairs=int(values.size),
    )


def _shortlist_z(values: np.ndarray, min_spread: float = 0.0) -> np.ndarray:
    """(C,) (values - median) / max(robust std, min_spread); zeros when undefined (C < 3 or no spread)."""
    spread = max(robust_std(values), min_spread)
    if values.size < 3 or spread <= 0:
        return np.zeros_like(values)
    return (values - float(np.median(values))) / spread


def local_evidence(
    inliers: np.ndarray, calibration: Calibration = NEUTRAL, conf: ScoringConf = default_conf
) -> np.ndarray:
    """(C,) z of log(1 + inliers) against the shortlist, the spread never below the map's wrong pairs'."""
    values = np.log1p(np.asarray(inliers, np.float64))
    return _shortlist_z(values, max(calibration.spread, conf.min_spread))


def global_evidence(distances: np.ndarray) -> np.ndarray:
    """(C,) z of the distance below the shortlist's median, in the shortlist's robust spread."""
    return -_shortlist_z(np.asarray(distances, np.float64))


def verification_gate(inliers: np.ndarray, calibration: Calibration = NEUTRAL) -> float:
    """In [0, 1]: how far the best verification of a shortlist rises above the map's wrong pairs.

    0 when no candidate verifies better than a typical wrong pair of the map (the median), 1 once the
    best is one wrong-pair spread above it.
    """
    values = np.log1p(np.asarray(inliers, np.float64))
    if values.size == 0:
        return 0.0
    return float(np.clip((values.max() - calibration.level) / calibration.spread, 0.0, 1.0))


def fused_score(
    inliers: np.ndarray,
    distances: np.ndarray,
    calibration: Calibration = NEUTRAL,
    conf: ScoringConf = default_conf,
) -> np.ndarray:
    """(C,) gate * local_weight * local evidence + global evidence; higher is better."""
    weight = conf.local_weight * verification_gate(inliers, calibration)
    return weight * local_evidence(inliers, calibration, conf) + global_evidence(distances)


def verified_z(inliers: float, calibration: Calibration = NEUTRAL) -> float:
    """How many of the map's wrong-pair spreads one candidate's log(1 + inliers) lies above their median."""
    return (float(np.log1p(inliers)) - calibration.level) / calibration.spread


def answer_confidence(
    top_fused: float, top_inliers: float, calibration: Calibration = NEUTRAL, conf: ScoringConf = default_conf
) -> float:
    """In [0, 1]: the probability that a single-frame top-1 is right, from its fused score (how far it
    stands out of its shortlist) and its inliers against the map's wrong pairs (how far it stands out of
    chance). A shortlist can be flat and its best still unverified, so both are needed.
    """
    a, b, c = conf.confidence_weights
    # a map never calibrated (no wrong pairs) has no scale for inliers: the fused score alone speaks
    verified = verified_z(top_inliers, calibration) if calibration.pairs else 0.0
    logit = a * top_fused + b * verified + c
    return float(1.0 / (1.0 + np.exp(-np.clip(logit, -50.0, 50.0))))


def sequence_confidence(mass: float, frame_confidence: float, trusted: bool, agrees: bool) -> float:
    """In [0, 1]: how sure the filtered answer is.

    Trusted, the answer carries the filter's belief mass around it, raised (noisy-or) by the frame's own
    confidence when the frame's top-1 lies within reach of it; untrusted, the answer is the frame's.
    """
    if not trusted:
        return float(frame_confidence)
    if agrees:
        return float(1.0 - (1.0 - mass) * (1.0 - frame_confidence))
    return float(mass)


def rank_order(scores: np.ndarray) -> np.ndarray:
    """(C,) candidate order, best first; ties keep the global retrieval order."""
    scores = np.asarray(scores, np.float64)
    return np.lexsort((np.arange(scores.size), -scores))
