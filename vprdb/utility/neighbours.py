"""The places within 2P of a position, found through a grid instead of a scan of all N positions.

A new place under the sampled estimator needs the places near it (those that are not its negatives),
and so does each place it refreshes: a scan of every position costs O(N) each time, ~10 ms at 1M
places. Here positions fall into square cells a little wider than 2P, so a place within 2P of a point
lies in its cell or one of the 8 around it. The cells' keys are kept sorted (one binary search per row
of three cells); places added since the last sort are scanned, and the sort is redone once they are
many. The answer is exactly `~negative_mask`'s: every candidate is tested with it, and positions no
cell can hold (not finite, or too far out for a key) are always candidates.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from .sums import negative_mask

_SPAN = 2**30  # cell coordinates kept in a key: |i| < _SPAN - 2
_MIN_TAIL = 1024  # unsorted places scanned before a re-sort (at least; or 1/64 of the map)


class NearIndex:
    """Rows of positions that are not negatives of a point (within 2P), in ascending row order."""

    def __init__(self, radius: float, positions: np.ndarray) -> None:
        self.radius = float(radius)
        # wider than 2P by a margin, so that rounding in the division never puts two points within 2P
        # more than one cell apart
        self._cell = 2.0 * self.radius * (1.0 + 1e-6)
        # the caller's array, never written to: the first add() copies it into room to grow (at 1M
        # places a copy with room for as many again held 32 MB in every query)
        self._positions = np.asarray(positions, np.float64).reshape(-1, 2)
        self._n = len(self._positions)
        self._sort()

    @property
    def positions(self) -> np.ndarray:
        return self._positions[: self._n]

    def add(self, position: np.ndarray) -> None:
        if self._n == self._positions.shape[0]:
            grown = np.zeros((max(16, 2 * self._n), 2))
            grown[: self._n] = self._positions[: self._n]
            self._positions = grown
        self._positions[self._n] = np.asarray(position, np.float64).reshape(2)
        self._n += 1
        if self._n - self._sorted > max(_MIN_TAIL, self._sorted // 64):
            self._sort()

    def near(self, position: np.ndarray) -> np.ndarray:
        """Rows within 2P of the position (not its negatives), ascending."""
        pos = np.asarray(position, np.float64).reshape(1, 2)
        cells, ok = self._cells(pos)
        if not ok[0]:
            candidates = np.arange(self._n)
        else:
            (ix, iy), parts = cells[0], [self._odd, np.arange(self._sorted, self._n)]
            for dy in (-1, 0, 1):
                lo = np.searchsorted(self._keys, _key(ix - 1, iy + dy), "left")
                hi = np.searchsorted(self._keys, _key(ix + 1, iy + dy), "right")
                parts.append(self._rows[lo:hi])
            candidates = np.sort(np.concatenate(parts))
        return candidates[~negative_mask(pos, self._positions[candidates], self.radius)[0]]

    def _cells(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((B, 2) int64 cells, (B,) whether each position has one: finite, within the keys' span, and
        P > 0)."""
        if not self.radius > 0:
            return np.zeros((len(positions), 2), np.int64), np.zeros(len(positions), bool)
        with np.errstate(invalid="ignore", over="ignore"):
            cells = np.floor(positions / self._cell)
            inside = np.abs(cells) < _SPAN - 2  # False for nan and inf too
        ok = inside[:, 0] & inside[:, 1]
        cells[~ok] = 0
        return cells.astype(np.int64), ok

    def _sort(self) -> None:
        cells, ok = self._cells(self.positions)
        rows = np.flatnonzero(ok)
        keys = _key(cells[rows, 0], cells[rows, 1])
        order = np.argsort(keys)  # near() sorts its candidates: ties need no order
        self._keys, self._rows, self._odd = keys[order], rows[order], np.flatnonzero(~ok)
        self._sorted = self._n


class TraverseCover:
    """How many traverses see a place: the distinct traverses among the places within P of it, its own
    included. Traverses of one route in other conditions see the same places (a frames map's aligned
    traverses share every position); drives down other streets do not.

    positions: (N, 2) and traverse_ids: (N,), by row. Counts are kept once asked (4 bytes a place): a
    stream's shortlists repeat their places.
    """

    def __init__(self, positions: np.ndarray, traverse_ids: np.ndarray, radius: float) -> None:
        self._positions = np.asarray(positions, np.float64).reshape(-1, 2)
        self._traverse_ids = np.asarray(traverse_ids)
        self._near = NearIndex(radius / 2.0, self._positions)  # it answers within twice its radius: P
        self._counts = np.zeros(len(self._positions), np.int32)  # 0: not counted yet

    def count(self, row: int) -> int:
        if not self._counts[row]:
            near = self._near.near(self._positions[row])
            self._counts[row] = np.unique(self._traverse_ids[near]).size
        return int(self._counts[row])

    def most(self, rows: Iterable[int]) -> int:
        """The most traverses any of the rows is seen in; 1 for none."""
        return max((self.count(int(r)) for r in rows), default=1)


def _key(ix, iy):
    """One sortable int64 per cell: row (iy) major, so a row's consecutive cells are contiguous."""
    return (np.asarray(iy, np.int64) + _SPAN) * (2 * _SPAN) + (np.asarray(ix, np.int64) + _SPAN)
