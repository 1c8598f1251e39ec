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
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .errors import VprdbError

SLICE_KINDS = ("official", "raw")
DEFAULT_TOP_X = 10
_BLOCK_ELEMENTS = 1 << 22  # rows x places per block of the batch Gram products (~32 MB of float64)


def distance_slices(vlad: np.ndarray, residuals: np.ndarray, kind: str = "official") -> np.ndarray:
    """(N, K, D) per-cluster vectors the utility distances are measured on.

    "official": the K-th slice of the final (intra- then globally L2-normalised) VLAD vector, as the official
    code measures them; "raw": the raw residual sums V_K of the paper's wording.
    """
    residuals = np.asarray(residuals)
    if residuals.ndim != 3:
        raise VprdbError(f"residuals must be (N, K, D), got shape {residuals.shape}")
    if kind == "raw":
        return residuals
    if kind != "official":
        raise VprdbError(f"utility distance must be one of {', '.join(SLICE_KINDS)} (got {kind!r})")
    n, k, d = residuals.shape
    vlad = np.asarray(vlad)
    if vlad.shape != (n, k * d):
        raise VprdbError(f"vlad must be (N, K*D) = ({n}, {k * d}), got shape {vlad.shape}")
    return vlad.reshape(n, k, d)


def negative_mask(positions_a: np.ndarray, positions_b: np.ndarray, radius: float) -> np.ndarray:
    """(A, B) bool: b is a negative of a, i.e. farther than 2P (places in (P, 2P] are neither)."""
    pa = np.asarray(positions_a, np.float64)
    pb = np.asarray(positions_b, np.float64)
    sq = ((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1)
    return sq > (2.0 * radius) ** 2


@dataclass
class UtilityState:
    """Sufficient statistics of a map's utility; the values follow from them in O(N K)."""

    ps_sum: np.ndarray  # (N, K) float64, sum of d_K(a, n) over a's negatives; 0 where K is absent from a
    neg_count: np.ndarray  # (N,) int64, number of negatives of a
    es_sum: np.ndarray  # (K,) float64, sum of ps_sum over all places

    @property
    def n(self) -> int:
        return int(self.neg_count.shape[0])


@dataclass
class UtilityUpdate:
    """What one insertion changes, for the store to persist in the place's own transaction."""

    ps_sum: np.ndarray  # (K,) float64, the new place's PS sums
    neg_count: int  # the new place's number of negatives
    touched: np.ndarray  # (T,) int64, existing places the new place is a negative of
    ps_delta: np.ndarray  # (T, K) float64, added to ps_sum[touched]
    neg_delta: np.ndarray  # (T,) int64, added to neg_count[touched] (all ones)
    es_sum: np.ndarray  # (K,) float64, the map's new absolute ES sums


def _check_inputs(slices: np.ndarray, presence: np.ndarray, positions: np.ndarray) -> None:
    if slices.ndim != 3:
        raise VprdbError(f"slices must be (N, K, D), got shape {slices.shape}")
    n, k, _ = slices.shape
    if presence.shape != (n, k):
        raise VprdbError(f"presence must be (N, K) = ({n}, {k}), got shape {presence.shape}")
    if positions.shape != (n, 2):
        raise VprdbError(f"positions must be (N, 2) = ({n}, 2), got shape {positions.shape}")


def batch_utility(
    slices: np.ndarray, presence: np.ndarray, positions: np.ndarray, radius: float
) -> UtilityState:
    """Utility of a fixed map from scratch: the reference the incremental state must equal. O(N^2 K D)."""
    slices = np.asarray(slices, np.float64)
    presence = np.asarray(presence, bool)
    positions = np.asarray(positions, np.float64)
    _check_inputs(slices, presence, positions)
    n, k, _ = slices.shape
    per_cluster = np.ascontiguousarray(slices.transpose(1, 0, 2))  # (K, N, D)
    sq_norms = (per_cluster**2).sum(-1)  # (K, N)
    ps_sum = np.zeros((n, k))
    neg_count = np.zeros(n, np.int64)
    block = max(1, _BLOCK_ELEMENTS // max(n, 1))
    for r0 in range(0, n, block):
        r1 = min(n, r0 + block)
        neg = negative_mask(positions[r0:r1], positions, radius)  # (B, N)
        neg_count[r0:r1] = neg.sum(1)
        for c in range(k):
            gram = per_cluster[c, r0:r1] @ per_cluster[c].T  # (B, N)
            sq = sq_norms[c, r0:r1, None] + sq_norms[c, None, :] - 2.0 * gram
            dist = np.sqrt(np.maximum(sq, 0.0, out=sq), out=sq)
            ps_sum[r0:r1, c] = np.where(neg, dist, 0.0).sum(1)
    ps_sum *= presence
    return UtilityState(ps_sum=ps_sum, neg_count=neg_count, es_sum=ps_sum.sum(0))


def es_values(state: UtilityState) -> np.ndarray:
    """(K,) ES utility: the ES sums over N (N - 1), as the official code normalises; zeros when N < 2."""
    n = state.n
    if n < 2:
        return np.zeros_like(state.es_sum, dtype=np.float64)
    return state.es_sum / (n * (n - 1.0))


def ps_values(state: UtilityState) -> np.ndarray:
    """(N, K) PS utility: mean distance to the place's negatives; nan where a place has no negatives."""
    counts = state.neg_count[:, None].astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, state.ps_sum / counts, np.nan)


def es_bins(es: np.ndarray) -> np.ndarray:
    """(K,) bool, True for the high-ES bin of the optimal 1-D two-means split.

    In 1-D the optimal k=2 partition is a threshold on the sorted values, so trying every cut between two
    distinct values is exact (a seeded k-means can stop at another split on the nearly flat ES values).
    Equal within-bin SSE: the lowest cut wins. The low bin holds the minimum; all values equal: all high.
    """
    es = np.asarray(es, np.float64)
    order = np.argsort(es, kind="stable")
    values = es[order]
    best_cut, best_sse = 0, np.inf
    for cut in range(1, len(values)):
        if values[cut] == values[cut - 1]:
            continue  # never split equal values between the bins
        low, high = values[:cut], values[cut:]
        sse = ((low - low.mean()) ** 2).sum() + ((high - high.mean()) ** 2).sum()
        if sse < best_sse:
            best_cut, best_sse = cut, sse
    high = np.ones(len(es), bool)
    high[order[:best_cut]] = False
    return high


def ps_ranking(ps_row: np.ndarray, presence_row: np.ndarray) -> np.ndarray:
    """Clusters by decreasing PS utility, present before absent (the official code scores absent ones 0
    and present ones mean + 1). Ties and nan (no negatives) rank by cluster index. Works on (..., K)."""
    ps_row = np.asarray(ps_row, np.float64)
    presence_row = np.asarray(presence_row, bool)
    score = np.where(presence_row, np.nan_to_num(ps_row, nan=-np.inf), 0.0)
    index = np.broadcast_to(np.arange(ps_row.shape[-1]), ps_row.shape)
    return np.lexsort((index, -score, ~presence_row), axis=-1)


def select_clusters(
    mode: str,
    ps_rank: np.ndarray,
    presence: np.ndarray,
    es_high: np.ndarray,
    top_x: int | None = None,
    clusters: Sequence[int] = (),
) -> np.ndarray:
    """(K,) bool: the clusters whose keypoints a reference place keeps under a selection mode.

    vanilla: all; es: high-ES clusters; ps: top X (default 10) of the PS ranking; es+ps: the PS ranking
    without low-ES clusters, top X'-1 where X' = number of high-ES clusters (or top X when given);
    clusters: the given list (the paper's Cluster Consistency baseline). As in the official code the cut
    is taken on the full ranking, absent clusters at its tail; the result keeps present clusters only.
    """
    ps_rank = np.asarray(ps_rank, np.int64)
    presence = np.asarray(presence, bool)
    es_high = np.asarray(es_high, bool)
    k = presence.shape[0]
    if top_x is not None and top_x < 0:
        raise VprdbError(f"top X must be >= 0 (got {top_x})")
    kept = np.zeros(k, bool)
    if mode == "vanilla":
        return np.ones(k, bool)
    if mode == "es":
        kept = es_high.copy()
    elif mode == "ps":
        kept[ps_rank[: DEFAULT_TOP_X if top_x is None else top_x]] = True
    elif mode == "es+ps":
        combined = ps_rank[es_high[ps_rank]]
        kept[combined[: max(len(combined) - 1, 0) if top_x is None else top_x]] = True
    elif mode == "clusters":
        chosen = np.asarray(clusters, np.int64)
        if chosen.size and (chosen.min() < 0 or chosen.max() >= k):
            raise VprdbError(f"cluster ids must lie in 0..{k - 1} (got {list(clusters)})")
        kept[chosen] = True
    else:
        raise VprdbError(f"unknown selection mode {mode!r}; choose vanilla, es, ps, es+ps or clusters")
    return kept & presence


def keypoint_mask(kept: np.ndarray, keypoint_clusters: np.ndarray) -> np.ndarray:
    """(N,) bool: keypoints whose cluster is kept."""
    kept = np.asarray(kept, bool)
    ids = np.asarray(keypoint_clusters, np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= kept.shape[0]):
        raise VprdbError(f"keypoint cluster ids must lie in 0..{kept.shape[0] - 1}")
    return kept[ids]


def _capacity_for(n: int) -> int:
    """The power of two (at least 16) that holds n places."""
    return max(16, 1 << (n - 1).bit_length())


class IncrementalUtility:
    """The utility state of a growing map, updated exactly on every insertion.

    Arrays live in preallocated buffers that double when full (amortised O(1) appends); slices are kept
    per cluster, (K, capacity, D) float64, so that one insertion is K matrix-vector products.
    Give the persisted sums with the slices to resume a map; give slices alone to recompute them.
    """

    def __init__(
        self,
        num_clusters: int,
        radius: float,
        slices: np.ndarray | None = None,
        presence: np.ndarray | None = None,
        positions: np.ndarray | None = None,
        ps_sum: np.ndarray | None = None,
        neg_count: np.ndarray | None = None,
        es_sum: np.ndarray | None = None,
    ):
        if radius <= 0:
            raise VprdbError(f"positive radius must be > 0 (got {radius})")
        self.num_clusters = int(num_clusters)
        self.radius = float(radius)
        self._n = 0
        self._dim: int | None = None
        self._es_sum = np.zeros(self.num_clusters)
        if slices is None:
            if any(a is not None for a in (presence, positions, ps_sum, neg_count, es_sum)):
                raise VprdbError("utility state given without the slices it was computed from")
            return
        slices = np.asarray(slices, np.float64)
        presence = np.asarray(presence, bool)
        positions = np.asarray(positions, np.float64)
        _check_inputs(slices, presence, positions)
        if slices.shape[1] != self.num_clusters:
            raise VprdbError(f"slices have {slices.shape[1]} clusters, the map has {self.num_clusters}")
        sums = (ps_sum, neg_count, es_sum)
        if all(a is None for a in sums):
            state = batch_utility(slices, presence, positions, self.radius)
        elif any(a is None for a in sums):
            raise VprdbError("utility state needs ps_sum, neg_count and es_sum together")
        else:
            state = UtilityState(
                np.asarray(ps_sum, np.float64),
                np.asarray(neg_count, np.int64),
                np.asarray(es_sum, np.float64),
            )
            n = slices.shape[0]
            shapes = (state.ps_sum.shape, state.neg_count.shape, state.es_sum.shape)
            if shapes != ((n, self.num_clusters), (n,), (self.num_clusters,)):
                raise VprdbError(f"utility state shapes {shapes} do not match {n} places")
        n = slices.shape[0]
        self._allocate(slices.shape[2], _capacity_for(n + 1))
        self._slices[:, :n] = slices.transpose(1, 0, 2)
        self._sq_norms[:, :n] = (self._slices[:, :n] ** 2).sum(-1)
        self._presence[:n] = presence
        self._positions[:n] = positions
        self._ps_sum[:n] = state.ps_sum
        self._neg_count[:n] = state.neg_count
        self._es_sum = state.es_sum.copy()
        self._n = n

    def _allocate(self, dim: int, capacity: int) -> None:
        k = self.num_clusters
        self._dim = dim
        self._slices = np.zeros((k, capacity, dim))
        self._sq_norms = np.zeros((k, capacity))
        self._presence = np.zeros((capacity, k), bool)
        self._positions = np.zeros((capacity, 2))
        self._ps_sum = np.zeros((capacity, k))
        self._neg_count = np.zeros(capacity, np.int64)

    def _grow(self) -> None:
        n, old = (
            self._n,
            (self._slices, self._sq_norms, self._presence, self._positions, self._ps_sum, self._neg_count),
        )
        self._allocate(self._dim, 2 * self._presence.shape[0])
        self._slices[:, :n] = old[0][:, :n]
        self._sq_norms[:, :n] = old[1][:, :n]
        for new, prev in zip(
            (self._presence, self._positions, self._ps_sum, self._neg_count), old[2:], strict=True
        ):
            new[:n] = prev[:n]

    @property
    def n(self) -> int:
        return self._n

    @property
    def capacity(self) -> int:
        return 0 if self._dim is None else self._presence.shape[0]

    @property
    def state(self) -> UtilityState:
        """A copy of the current sums."""
        n = self._n
        if self._dim is None:
            return UtilityState(np.zeros((0, self.num_clusters)), np.zeros(0, np.int64), self._es_sum.copy())
        return UtilityState(self._ps_sum[:n].copy(), self._neg_count[:n].copy(), self._es_sum.copy())

    @property
    def slices(self) -> np.ndarray:
        """(N, K, D) stored slices in insertion order (a view)."""
        return self._slices[:, : self._n].transpose(1, 0, 2)

    @property
    def presence(self) -> np.ndarray:
        return self._presence[: self._n]

    @property
    def positions(self) -> np.ndarray:
        return self._positions[: self._n]

    def add(self, slices: np.ndarray, presence: np.ndarray, position: np.ndarray) -> UtilityUpdate:
        """Insert one place and update every sum it changes; O(N K D)."""
        x = np.asarray(slices, np.float64)
        p = np.asarray(presence, bool)
        pos = np.asarray(position, np.float64).reshape(-1)
        k = self.num_clusters
        if x.ndim != 2 or x.shape[0] != k or (self._dim is not None and x.shape[1] != self._dim):
            raise VprdbError(f"slices must be (K, D) = ({k}, {self._dim or 'D'}), got shape {x.shape}")
        if p.shape != (k,) or pos.shape != (2,):
            raise VprdbError(f"presence must be ({k},) and position (2,), got {p.shape} and {pos.shape}")
        if self._dim is None:
            self._allocate(x.shape[1], _capacity_for(1))
        elif self._n == self.capacity:
            self._grow()

        n = self._n
        touched = np.flatnonzero(negative_mask(self._positions[:n], pos[None], self.radius)[:, 0])
        x_sq = (x**2).sum(-1)  # (K,)
        if touched.size:
            dots = np.matmul(self._slices[:, :n], x[:, :, None])[..., 0]  # (K, n)
            sq = self._sq_norms[:, :n] + x_sq[:, None] - 2.0 * dots
            dist = np.sqrt(np.maximum(sq, 0.0, out=sq), out=sq)[:, touched].T  # (T, K)
        else:
            dist = np.zeros((0, k))
        own = dist.sum(0) * p
        ps_delta = dist * self._presence[touched]
        neg_delta = np.ones(touched.size, np.int64)

        self._ps_sum[touched] += ps_delta
        self._neg_count[touched] += 1
        self._es_sum = self._es_sum + own + ps_delta.sum(0)
        self._slices[:, n] = x
        self._sq_norms[:, n] = x_sq
        self._presence[n] = p
        self._positions[n] = pos
        self._ps_sum[n] = own
        self._neg_count[n] = touched.size
        self._n = n + 1
        return UtilityUpdate(own, int(touched.size), touched, ps_delta, neg_delta, self._es_sum.copy())

    def add_many(
        self, slices: np.ndarray, presence: np.ndarray, positions: np.ndarray
    ) -> list[UtilityUpdate]:
        """Insert places in order; one update each, to be applied in the same order."""
        return [self.add(s, p, q) for s, p, q in zip(slices, presence, positions, strict=True)]
