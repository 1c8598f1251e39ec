"""ES/PS sums and values over a whole map (batch), and the 1-D two-bin split of ES values."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import VprdbError

SLICE_KINDS = ("official", "raw")
_BLOCK_ELEMENTS = 1 << 22  # rows x places per block of the batch Gram products (~32 MB of float64)


def distance_slices(vlad: np.ndarray, residuals: np.ndarray, kind: str = "official") -> np.ndarray:
    """(N, K, D) per-cluster vectors the utility distances are measured on.

    "official": the K-th slice of the final (intra- then globally L2-normalised) VLAD vector, as the official
    code measures them; "raw": the raw residual sums V_K of the paper's wording. For "official" the
    residuals may be (N, K, 0): only their shape is read, so a caller can leave the stored ones unread.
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
    if d == 0 and vlad.ndim == 2 and k and vlad.shape[1] % k == 0:
        d = vlad.shape[1] // k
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
class BatchUpdate:
    """What inserting several places changes, summed over them: the store persists it in one transaction."""

    ps_sum: np.ndarray  # (B, K) float64, the new places' PS sums once the whole batch is in
    neg_count: np.ndarray  # (B,) int64, the new places' numbers of negatives
    touched: np.ndarray  # (T,) int64, places that existed before the batch and gained a negative in it
    ps_delta: np.ndarray  # (T, K) float64, added to ps_sum[touched]
    neg_delta: np.ndarray  # (T,) int64, added to neg_count[touched]
    es_sum: np.ndarray  # (K,) float64, the map's new absolute ES sums


@dataclass
class UtilityUpdate:
    """What one insertion changes, for the store to persist in the place's own transaction."""

    ps_sum: np.ndarray  # (K,) float64, the new place's PS sums
    neg_count: int  # the new place's number of negatives
    touched: np.ndarray  # (T,) int64, existing places the new place is a negative of
    ps_delta: np.ndarray  # (T, K) float64, added to ps_sum[touched]
    neg_delta: np.ndarray  # (T,) int64, added to neg_count[touched] (all ones)
    es_sum: np.ndarray  # (K,) float64, the map's new absolute ES sums


def check_inputs(slices: np.ndarray, presence: np.ndarray, positions: np.ndarray) -> None:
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
    check_inputs(slices, presence, positions)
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
