"""k-means and nearest-centroid assignment in numpy: the encoders' vocabularies and the index's coarse lists.

Numpy only, so the store fits its index without the models (and without torch).
"""

from __future__ import annotations

import numpy as np

from .errors import VprdbError

# Rows of the score matrix computed at once: 4M entries (32 MB in float64) whatever the number of centres.
SCORE_BLOCK = 1 << 22


def nearest(x: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(N, D) rows, (K, D) centres -> (N,) int64 index of the nearest centre (L2), in x's precision.

    ||x - c||^2 = ||x||^2 - 2 x.c + ||c||^2 and the first term does not change the argmin, so the
    score is 2 x.c - ||c||^2, maximised. The rows go through in blocks so that the (rows, K) score
    matrix stays small at 1M rows; a row's score does not depend on the block it is in.
    """
    c_sq = np.einsum("ij,ij->i", centres, centres)
    out = np.empty(len(x), np.int64)
    rows = max(1, SCORE_BLOCK // max(len(centres), 1))
    for start in range(0, len(x), rows):
        scores = x[start : start + rows] @ centres.T
        scores *= 2
        scores -= c_sq
        out[start : start + rows] = scores.argmax(1)
    return out


def kmeans_pp_init(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding: each next centre drawn with probability proportional to D(x)^2."""
    sq = np.einsum("ij,ij->i", x, x)
    centres = [x[rng.integers(len(x))]]
    d2 = np.maximum(sq - 2 * (x @ centres[0]) + centres[0] @ centres[0], 0)
    for _ in range(1, k):
        total = d2.sum()
        index = rng.choice(len(x), p=d2 / total) if total > 0 else rng.integers(len(x))
        centres.append(x[index])
        d2 = np.minimum(d2, np.maximum(sq - 2 * (x @ centres[-1]) + centres[-1] @ centres[-1], 0))
    return np.stack(centres)


def fit_kmeans(
    cells: np.ndarray, k: int, seed: int = 0, max_cells: int | None = 100_000, iterations: int = 50
) -> np.ndarray:
    """Deterministic Lloyd k-means: (M, D) cells -> (K, D) float32 centroids.

    A seeded subsample of at most `max_cells` (None: all of them), seeded k-means++, at most
    `iterations` rounds (stops early when no cell moves). An emptied cluster takes the cell farthest
    from its centre. float64 keeps the result independent of the BLAS thread count.
    """
    cells = np.asarray(cells)
    if cells.ndim != 2 or len(cells) < k:
        raise VprdbError(f"a vocabulary of {k} clusters needs at least {k} feature cells (got {cells.shape})")
    rng = np.random.default_rng(seed)
    if max_cells is not None and len(cells) > max_cells:
        cells = cells[np.sort(rng.choice(len(cells), max_cells, replace=False))]
    x = cells.astype(np.float64)
    columns = np.ascontiguousarray(x.T)
    centres = kmeans_pp_init(x, k, rng)
    labels = None
    for _ in range(iterations):
        new_labels = nearest(x, centres)
        if labels is not None and np.array_equal(new_labels, labels):
            break
        labels = new_labels
        counts = np.bincount(labels, minlength=k)
        sums = np.stack([np.bincount(labels, weights=col, minlength=k) for col in columns], 1)
        empty = np.flatnonzero(counts == 0)
        if len(empty):
            d2 = ((x - centres[labels]) ** 2).sum(1)
        for j in empty:
            far = d2.argmax()
            sums[labels[far]] -= x[far]
            counts[labels[far]] -= 1
            sums[j], counts[j] = x[far], 1
            labels[far] = j
            d2[far] = 0
        centres = sums / np.maximum(counts, 1)[:, None]
    return centres.astype(np.float32)
