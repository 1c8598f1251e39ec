"""The in-memory global index: every place's VLAD vector in one contiguous float32 matrix.

Exact L2 search: the nearest found through one matrix product, ||q - x||^2 = ||q||^2 + ||x||^2 - 2 q.x,
and a partial sort; their distances then computed again from the differences. In float32 the expanded
form loses up to ~1e-5 of a squared distance to cancellation, and how much depends on the BLAS kernel:
a place's own vector came out 0.0055 from itself on an AVX2 machine, 0 on others.
"""

from __future__ import annotations

import numpy as np

from ..errors import VprdbError


class GlobalIndex:
    def __init__(self, place_ids: np.ndarray, vectors: np.ndarray) -> None:
        self.place_ids = np.asarray(place_ids, np.int64)
        self.vectors = np.ascontiguousarray(vectors, np.float32)
        if self.vectors.ndim != 2 or self.vectors.shape[0] != self.place_ids.shape[0]:
            raise VprdbError(
                f"vectors must be (N, dim) for N={len(self.place_ids)}, got {self.vectors.shape}"
            )
        self._sq_norms = np.einsum("ij,ij->i", self.vectors, self.vectors)

    def __len__(self) -> int:
        return int(self.place_ids.shape[0])

    @property
    def dim(self) -> int:
        return int(self.vectors.shape[1])

    def search(self, queries: np.ndarray, top_c: int) -> tuple[np.ndarray, np.ndarray]:
        """(place_ids (B, C), L2 distances (B, C)), nearest first; C = min(top_c, N)."""
        q = np.asarray(queries, np.float32)
        q = q.reshape(1, -1) if q.ndim == 1 else q
        if q.shape[1] != self.dim:
            raise VprdbError(f"query dimension {q.shape[1]} does not match the index ({self.dim})")
        c = min(int(top_c), len(self))
        if c <= 0:
            return np.zeros((q.shape[0], 0), np.int64), np.zeros((q.shape[0], 0), np.float32)
        sq = (q * q).sum(1, keepdims=True) + self._sq_norms[None, :] - 2.0 * (q @ self.vectors.T)
        if c < len(self):
            part = np.argpartition(sq, c - 1, axis=1)[:, :c]
        else:
            part = np.broadcast_to(np.arange(len(self)), sq.shape)
        part_sq = np.empty(part.shape, np.float32)
        for b in range(len(q)):  # one query at a time keeps the (C, dim) differences small
            diff = self.vectors[part[b]] - q[b]
            part_sq[b] = np.einsum("ij,ij->i", diff, diff)
        order = np.argsort(part_sq, axis=1, kind="stable")
        rows = np.take_along_axis(part, order, axis=1)
        dist = np.sqrt(np.take_along_axis(part_sq, order, axis=1))
        return self.place_ids[rows], dist.astype(np.float32)
