"""Soft selection: each verified inlier counts by its reference keypoint's cluster utility.

The hard modes keep or drop whole clusters; a soft mode keeps the keypoints of a hard cut (all of
them, or the high-ES clusters) and weighs each inlier by PS(place, cluster)^power, so a match in a
cluster that tells the place apart from its negatives counts more than one in a cluster every place
shares (repeated texture, sky, road). Weights are scaled to mean 1 over the place's matched-against
keypoints: a place whose clusters are all equally useful scores exactly its inlier count, and the
weighted count stays on the scale the map's wrong-pair calibration was measured on.
"""

from __future__ import annotations

import numpy as np

from ..errors import VprdbError
from ..types import MatchResult


def cluster_weights(ps: np.ndarray, power: float) -> np.ndarray:
    """(..., K) PS utility ^ power; a row without PS values (a place with no negatives) weighs all alike."""
    if not np.isfinite(power) or power < 0:
        raise VprdbError(f"soft weighting power must be a finite number >= 0 (got {power})")
    ps = np.asarray(ps, np.float64)
    known = np.isfinite(ps).any(axis=-1, keepdims=True)
    weights = np.where(np.isfinite(ps), np.maximum(ps, 0.0), 0.0) ** power
    return np.where(known, weights, 1.0)


def keypoint_weights(weights: np.ndarray, keypoint_clusters: np.ndarray) -> np.ndarray:
    """(N,) each keypoint's cluster weight, scaled to mean 1 over the N keypoints: exactly 1 where all
    weigh alike (or nothing weighs), so such a place counts its inliers as a hard mode does."""
    weights = np.asarray(weights, np.float64)
    ids = np.asarray(keypoint_clusters, np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= weights.shape[0]):
        raise VprdbError(f"keypoint cluster ids must lie in 0..{weights.shape[0] - 1}")
    per_keypoint = weights[ids]
    if not ids.size or per_keypoint.min() == per_keypoint.max() or per_keypoint.max() <= 0:
        return np.ones(ids.size)
    return per_keypoint / per_keypoint.mean()


def weighted_inliers(match: MatchResult, reference_weights: np.ndarray) -> float:
    """The sum of the reference-side weights of a match's inliers (its inlier count when all are 1)."""
    reference = np.asarray(match.matches, np.int64)[np.asarray(match.inliers, bool), 1]
    return float(np.asarray(reference_weights, np.float64)[reference].sum())
