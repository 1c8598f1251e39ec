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
  spread): a shortlist that verifies no better than wrong places do keeps its global order. Chance
  inliers grow with the keypoints matched, and the wrong pairs were verified over all of a place's
  keypoints, so a selection that keeps fewer (ES+PS at a small top X) meets a chance level lowered by
  the share it keeps (`chance_level`); unscaled, the gate closed on right answers at storage 0.5.

Flat verification leaves the global order standing; one decisive verification overrides it. The map
contributes only its wrong pairs: its positive pairs are same-condition (day against day) and overstate
the evidence a query sees, and places just beyond 2P on a dense traverse still overlap in view, so the
wrong pairs are random places far away (see `vprdb.pipeline.calibration`). On the GardensPoint, Nordland
and synthetic traces the gate never closed on a correct answer (R@1 within 0.5 of the ungated score).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np

MAD_TO_STD = 1.4826


@dataclass(frozen=True)
class ScoringConf:
    """Settings of the fused score; `local_weight` was chosen on GardensPoint day_right -> night_right
    with the fundamental-matrix verifier (docs/scoring.md)."""

    local_weight: float = 6.0  # local z units per global z unit
    floor_quantile: float = 0.95  # quantile of the wrong pairs' log(1 + inliers) reported as their floor
    min_spread: float = 0.15  # lower bound of any spread of log(1 + inliers)
    # confidence = sigmoid(a * fused top-1 + b * verified z of its inliers + c), fitted by logistic
    # regression on GardensPoint day_right -> night_right (200 queries, vanilla, this score and verifier);
    # see docs/scoring.md
    confidence_weights: tuple[float, float, float] = (0.081, 0.363, -1.402)


default_conf = ScoringConf()


@dataclass(frozen=True)
class Calibration:
    """A map's wrong-pair noise of verification, measured on its own places.

    level: the wrong pairs' median log(1 + inliers), where the gate starts to open; spread: their robust
    std, the unit of the gate and the lower bound of the local unit; floor: their `floor_quantile`, what
    verification reaches by chance (for people); pairs: how many wrong pairs were verified (0: no
    evidence, the shortlist is the only null); keypoints: the median keypoints their references offered
    (0: not recorded, as in calibrations stored before it was; the level is then taken as it is);
    sample_inliers: the points the verifier's model fits exactly (7 for a fundamental matrix, 4 for a
    homography), which any pair given a model verifies with, however few keypoints it offers.
    """

    level: float
    spread: float
    floor: float
    pairs: int
    keypoints: float = 0.0
    sample_inliers: float = 0.0

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, float | str]) -> Calibration:
        return cls(
            float(values["level"]),
            float(values["spread"]),
            float(values["floor"]),
            int(values["pairs"]),
            float(values.get("keypoints", 0.0)),
            float(values.get("sample_inliers", 0.0)),
        )

    @classmethod
    def parse(cls, record: object) -> Calibration | None:
        """A stored record as a calibration; None when it does not read as one (not an object, a key
        missing, a value that is no number, or level, spread or floor not finite)."""
        try:
            calibration = cls.from_dict(record)  # type: ignore[arg-type]
        except (TypeError, KeyError, ValueError, AttributeError):
            return None
        finite = np.isfinite([calibration.level, calibration.spread, calibration.floor]).all()
        return calibration if finite and calibration.pairs >= 0 else None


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


def calibrate(
    wrong_pair_inliers: np.ndarray, keypoints: np.ndarray | None = None, conf: ScoringConf = default_conf
) -> Calibration:
    """The map's calibration from the inliers (M,) of M verified wrong pairs and the keypoints (M,) their
    references offered; none: `NEUTRAL`."""
    values = np.log1p(np.asarray(wrong_pair_inliers, np.float64))
    if values.size == 0:
        return NEUTRAL
    return Calibration(
        level=float(np.median(values)),
        spread=max(robust_std(values), conf.min_spread),
        floor=float(np.quantile(values, conf.floor_quantile)),
        pairs=int(values.size),
        keypoints=float(np.median(keypoints)) if keypoints is not None and len(keypoints) else 0.0,
    )


def chance_level(calibration: Calibration, n_ref: np.ndarray | None = None) -> float:
    """The wrong pairs' median log(1 + inliers), for a shortlist whose candidates keep `n_ref` (C,)
    keypoints: chance inliers scale with the keypoints offered, so the level moves by log of the share
    the shortlist keeps of what the calibration's references offered. Unscaled without either count.

    The scaling stops at the verifier's minimal sample (`sample_inliers`), or at the measured level if
    that is lower: a model fits its own sample exactly, so a few kept keypoints still verify with that
    many by chance (a map whose places keep 128 keypoints against the calibration's 2048 would
    otherwise put chance at 1 inlier, and an answer with 11 at a confidence of 0.9999).
    """
    # not recorded (0), or a stored value that is no count (NaN, inf, negative): the level as measured
    if n_ref is None or not 0 < calibration.keypoints < np.inf or len(n_ref) == 0:
        return calibration.level
    kept = float(np.median(np.asarray(n_ref, np.float64)))
    if kept <= 0:
        return calibration.level
    scaled = calibration.level + float(np.log(kept / calibration.keypoints))
    return max(scaled, min(calibration.level, float(np.log1p(max(calibration.sample_inliers, 0.0)))))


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


def verification_gate(
    inliers: np.ndarray, calibration: Calibration = NEUTRAL, n_ref: np.ndarray | None = None
) -> float:
    """In [0, 1]: how far the best verification of a shortlist rises above the map's wrong pairs.

    0 when no candidate verifies better than a typical wrong pair of the map (the median, at the
    shortlist's kept keypoints `n_ref`), 1 once the best is one wrong-pair spread above it.
    """
    values = np.log1p(np.asarray(inliers, np.float64))
    if values.size == 0:
        return 0.0
    level = chance_level(calibration, n_ref)
    return float(np.clip((values.max() - level) / calibration.spread, 0.0, 1.0))


def fused_score(
    inliers: np.ndarray,
    distances: np.ndarray,
    calibration: Calibration = NEUTRAL,
    conf: ScoringConf = default_conf,
    n_ref: np.ndarray | None = None,
) -> np.ndarray:
    """(C,) gate * local_weight * local evidence + global evidence; higher is better.

    n_ref: (C,) the candidates' kept keypoints, which set the chance level of the gate.
    """
    weight = conf.local_weight * verification_gate(inliers, calibration, n_ref)
    return weight * local_evidence(inliers, calibration, conf) + global_evidence(distances)


def verified_z(inliers: float, calibration: Calibration = NEUTRAL, n_ref: np.ndarray | None = None) -> float:
    """How many of the map's wrong-pair spreads one candidate's log(1 + inliers) lies above their median
    (at the shortlist's kept keypoints `n_ref`)."""
    return (float(np.log1p(inliers)) - chance_level(calibration, n_ref)) / calibration.spread


def chance_inliers(calibration: Calibration, n_ref: np.ndarray | None = None) -> float:
    """The inliers a typical wrong place gets by chance at these kept keypoints: what a candidate left
    unverified counts as in its shortlist's statistics."""
    return float(np.expm1(chance_level(calibration, n_ref)))


def is_decisive(
    inliers: np.ndarray, calibration: Calibration, n_ref: np.ndarray | None, decisive_z: float
) -> bool:
    """Whether the best of these verified candidates stands `decisive_z` wrong-pair spreads above chance
    (at their kept keypoints); never on a map without a calibration, which has no scale for chance."""
    if not calibration.pairs or len(inliers) == 0:
        return False
    return verified_z(float(np.max(inliers)), calibration, n_ref) >= decisive_z


def verified_count(
    inliers: np.ndarray,
    calibration: Calibration,
    n_ref: np.ndarray,
    decisive_z: float,
    first: int,
    step: int,
) -> int:
    """How many candidates, verified in retrieval order, a decisive stop verifies: the first `first`,
    then `step` at a time until `is_decisive` holds for those verified (or all are). `inliers` and
    `n_ref` (C,) are in retrieval order; the query verifies the same way, so this says what it did."""
    for count in verification_steps(len(inliers), first, step):
        if count == len(inliers) or is_decisive(inliers[:count], calibration, n_ref[:count], decisive_z):
            return count
    return 0


def verification_steps(total: int, first: int, step: int) -> Iterator[int]:
    """The counts of candidates verified after each step of a decisive stop: `first`, then `step` more
    at a time, up to `total` (nothing for an empty shortlist)."""
    count = min(first, total)
    while count < total:
        yield count
        count = min(count + max(step, 1), total)
    if total:
        yield total


def answer_confidence(
    top_fused: float,
    top_inliers: float,
    calibration: Calibration = NEUTRAL,
    conf: ScoringConf = default_conf,
    n_ref: np.ndarray | None = None,
) -> float:
    """In [0, 1]: the probability that a single-frame top-1 is right, from its fused score (how far it
    stands out of its shortlist) and its inliers against the map's wrong pairs (how far it stands out of
    chance, at the shortlist's kept keypoints `n_ref`). A shortlist can be flat and its best still
    unverified, so both are needed.
    """
    a, b, c = conf.confidence_weights
    # a map never calibrated (no wrong pairs) has no scale for inliers: the fused score alone speaks
    verified = verified_z(top_inliers, calibration, n_ref) if calibration.pairs else 0.0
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
