"""Which clusters, and so which keypoints, a reference place keeps under a selection mode."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..config import SOFT_CUTS
from ..errors import VprdbError

DEFAULT_TOP_X = 10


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
    clusters: the given list (the paper's Cluster Consistency baseline); a soft mode keeps what its hard
    cut keeps (`SOFT_CUTS`). As in the official code the cut is taken on the full ranking, absent clusters
    at its tail; the result keeps present clusters only.
    """
    mode = SOFT_CUTS.get(mode, mode)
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
        raise VprdbError(
            f"unknown selection mode {mode!r}; choose vanilla, es, ps, es+ps, clusters, ps-soft or es+ps-soft"
        )
    return kept & presence


def keypoint_mask(kept: np.ndarray, keypoint_clusters: np.ndarray) -> np.ndarray:
    """(N,) bool: keypoints whose cluster is kept."""
    kept = np.asarray(kept, bool)
    ids = np.asarray(keypoint_clusters, np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= kept.shape[0]):
        raise VprdbError(f"keypoint cluster ids must lie in 0..{kept.shape[0] - 1}")
    return kept[ids]


def select_clusters_rows(
    mode: str,
    ps_rank: np.ndarray,
    presence: np.ndarray,
    es_high: np.ndarray,
    top_x: int | None = None,
    clusters: Sequence[int] = (),
) -> np.ndarray:
    """(N, K) bool: `select_clusters` for the places of (N, K) rankings and presence at once."""
    mode = SOFT_CUTS.get(mode, mode)
    ps_rank = np.asarray(ps_rank, np.int64).reshape(-1, np.shape(presence)[-1])
    presence = np.asarray(presence, bool).reshape(ps_rank.shape)
    es_high = np.asarray(es_high, bool)
    if mode not in ("ps", "es+ps"):  # the same clusters for every place, then its own presence
        one = select_clusters(
            mode, np.arange(es_high.shape[0]), np.ones_like(es_high), es_high, top_x, clusters
        )
        return np.broadcast_to(one, presence.shape) & (presence | (mode == "vanilla"))
    if top_x is not None and top_x < 0:
        raise VprdbError(f"top X must be >= 0 (got {top_x})")
    if mode == "ps":
        eligible = np.ones(ps_rank.shape, bool)
        limit = DEFAULT_TOP_X if top_x is None else top_x
    else:  # the PS ranking without low-ES clusters, X'-1 of them
        eligible = es_high[ps_rank]
        limit = max(int(es_high.sum()) - 1, 0) if top_x is None else top_x
    taken = eligible & (np.cumsum(eligible, axis=1) <= limit)
    kept = np.zeros(ps_rank.shape, bool)
    np.put_along_axis(kept, ps_rank, taken, axis=1)
    return kept & presence
