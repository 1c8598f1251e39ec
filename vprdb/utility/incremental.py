"""The exact incremental utility engine of a growing map."""

from __future__ import annotations

import numpy as np

from ..errors import VprdbError
from .sums import UtilityState, UtilityUpdate, batch_utility, check_inputs, negative_mask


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
        check_inputs(slices, presence, positions)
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
