"""Environment- and Place-Specific utility of VLAD clusters (HEAPUtil), in batch and incrementally.

Semantics follow the official code (Nik-V9/HEAPUtil `utility.py`):
- the negatives of place a are the places farther than 2P from it (a place at exactly 2P is not one);
- for every cluster K present in a, d_K(a, n) = ||V_K(a) - V_K(n)|| is taken over *all* negatives n of a,
  whether or not K is present in n;
- PS sum of (a, K) = sum of those distances (0 when K is absent from a); PS value = sum / #negatives;
- ES sum of K = sum of the PS sums of K over all places; ES value = ES sum / (N (N - 1)).

The state (ps_sum, neg_count, es_sum) is a sum over ordered (place, negative) pairs, so a new place x adds
its own row and, to every existing place a it is a negative of, d_K(a, x) for the clusters present in a:
an exact O(N K D) update. Distances use ||u||^2 + ||v||^2 - 2 u.v in float64 so that each update is one
BLAS pass over the stored slices.

Modules: `sums` (batch sums, values, ES bins), `incremental` (the exact engine of a growing map),
`selection` (the kept clusters of each mode), `weighting` (the soft modes' inlier weights), `view` (a
reader's snapshot), `neighbours` (the places near a position, the traverses that see a place). Pure
numpy, no I/O.
"""

from .incremental import IncrementalUtility
from .neighbours import TraverseCover
from .selection import DEFAULT_TOP_X, keypoint_mask, ps_ranking, select_clusters
from .sums import (
    SLICE_KINDS,
    UtilityState,
    UtilityUpdate,
    batch_utility,
    distance_slices,
    es_bins,
    es_values,
    negative_mask,
    ps_values,
)
from .view import UtilityView
from .weighting import cluster_weights, keypoint_weights, weighted_inliers

__all__ = [
    "DEFAULT_TOP_X",
    "SLICE_KINDS",
    "IncrementalUtility",
    "TraverseCover",
    "UtilityState",
    "UtilityUpdate",
    "UtilityView",
    "batch_utility",
    "cluster_weights",
    "distance_slices",
    "es_bins",
    "es_values",
    "keypoint_mask",
    "keypoint_weights",
    "negative_mask",
    "ps_ranking",
    "ps_values",
    "select_clusters",
    "weighted_inliers",
]
