"""The exact incremental utility engine of a growing map."""

from __future__ import annotations

import numpy as np

from ..errors import VprdbError
from .sums import BatchUpdate, UtilityState, UtilityUpdate, batch_utility, check_inputs, negative_mask

_BLOCK_ELEMENTS = 1 << 21  # distances per block of stored places x new places (16 MB of float64)
_MAX_BATCH = 32  # new places whose distances are computed together


def _capacity_for(n: int) -> int:
    """The power of two (at least 16) that holds n places."""
    return max(16, 1 << (n - 1).bit_length())


class IncrementalUtility:
    """The utility state of a growing map, updated exactly on every insertion.

    Arrays live in preallocated buffers that double when full (amortised O(1) appends); slices are kept
    per cluster, (K, capacity, D) float64, so that a batch of insertions is K matrix products.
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
        slices = np.asarray(slices)  # float32 slices stay float32 until copied into the float64 buffer
        if slices.dtype.kind != "f":
            slices = slices.astype(np.float64)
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
        for c in range(self.num_clusters):  # one cluster at a time: no (N, K, D) float64 temporaries
            self._slices[c, :n] = slices[:, c]
            self._sq_norms[c, :n] = (self._slices[c, :n] ** 2).sum(-1)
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
        batch = self.add_many(x[None], p[None], pos[None])
        return UtilityUpdate(
            batch.ps_sum[0],
            int(batch.neg_count[0]),
            batch.touched,
            batch.ps_delta,
            batch.neg_delta,
            batch.es_sum,
        )

    def add_many(self, slices: np.ndarray, presence: np.ndarray, positions: np.ndarray) -> BatchUpdate:
        """Insert places in order, as many `add` calls would, and return what they change together.

        The distances of a batch to the stored places are one matrix product per cluster, so the stored
        slices are read once a batch rather than once a place. O(B N K D).
        """
        x = np.asarray(slices, np.float64)
        p = np.asarray(presence, bool)
        pos = np.asarray(positions, np.float64)
        k = self.num_clusters
        if x.ndim != 3 or x.shape[1] != k or (self._dim is not None and x.shape[2] != self._dim):
            raise VprdbError(f"slices must be (B, K, D) = (B, {k}, {self._dim or 'D'}), got shape {x.shape}")
        b = x.shape[0]
        if p.shape != (b, k) or pos.shape != (b, 2):
            raise VprdbError(
                f"presence must be ({b}, {k}) and positions ({b}, 2), got {p.shape} and {pos.shape}"
            )
        n0 = self._n
        if self._dim is None:
            self._allocate(x.shape[2], _capacity_for(max(b, 1)))
        while self.capacity < n0 + b:
            self._grow()
        received = np.zeros((n0, k))  # what the places stored before the batch gain from it
        gained = np.zeros(n0, np.int64)
        for s in range(0, b, _MAX_BATCH):
            self._insert(
                x[s : s + _MAX_BATCH], p[s : s + _MAX_BATCH], pos[s : s + _MAX_BATCH], received, gained
            )
        touched = np.flatnonzero(gained)
        return BatchUpdate(
            self._ps_sum[n0 : n0 + b].copy(),
            self._neg_count[n0 : n0 + b].copy(),
            touched,
            received[touched],
            gained[touched],
            self._es_sum.copy(),
        )

    def _insert(
        self, x: np.ndarray, p: np.ndarray, pos: np.ndarray, received: np.ndarray, gained: np.ndarray
    ) -> None:
        """Append places x (B, K, D) and add the distance of every (earlier place, new place) negative pair
        to both sums; the increments of the first len(gained) places are also added to received/gained."""
        n, b, k = self._n, x.shape[0], self.num_clusters
        end = n + b
        x_sq = (x**2).sum(-1).T  # (K, B)
        self._slices[:, n:end] = x.transpose(1, 0, 2)
        self._sq_norms[:, n:end] = x_sq
        self._presence[n:end] = p
        self._positions[n:end] = pos
        self._ps_sum[n:end] = 0.0
        self._neg_count[n:end] = 0
        columns = x.transpose(1, 2, 0)  # (K, D, B)
        new_index = np.arange(n, end)
        own = np.zeros((k, b))
        own_count = np.zeros(b, np.int64)
        es_gain = np.zeros(k)
        step = max(1, _BLOCK_ELEMENTS // (k * b))
        for r0 in range(0, end - 1, step):
            r1 = min(end - 1, r0 + step)
            # a new place pairs with the places before it: stored ones and those earlier in the batch
            neg = negative_mask(self._positions[r0:r1], pos, self.radius)
            neg &= np.arange(r0, r1)[:, None] < new_index[None, :]  # (R, B)
            if not neg.any():
                continue
            sq = (
                self._sq_norms[:, r0:r1, None]
                + x_sq[:, None, :]
                - 2.0 * np.matmul(self._slices[:, r0:r1], columns)
            )
            dist = np.sqrt(np.maximum(sq, 0.0, out=sq), out=sq)  # (K, R, B)
            np.copyto(dist, 0.0, where=~neg)
            own += dist.sum(1)
            own_count += neg.sum(0)
            got = dist.sum(2).T * self._presence[r0:r1]  # (R, K)
            count = neg.sum(1)
            self._ps_sum[r0:r1] += got
            self._neg_count[r0:r1] += count
            es_gain += got.sum(0)
            m = min(r1, received.shape[0])
            if r0 < m:
                received[r0:m] += got[: m - r0]
                gained[r0:m] += count[: m - r0]
        own = own.T * p
        self._ps_sum[n:end] += own
        self._neg_count[n:end] += own_count
        self._es_sum = self._es_sum + own.sum(0) + es_gain
        self._n = end
