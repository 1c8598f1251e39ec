"""The map's utility as a reader sees it: ES values and bins, PS values and rankings, one row per place.

Compact for large maps: PS values in float32 (64 bytes a place at K=16), rankings and kept-cluster
masks computed when asked (for one place, or vectorised for many), a row lookup by binary search
instead of a dict of a million Python ints. A map under the sampled estimator gives its view a
`PsSource`: the PS values of the places a reader asks for are then estimated afresh against today's
map (once each), in place of the stored estimates, which date from a smaller map.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..config import SOFT_CUTS
from .selection import ps_ranking, select_clusters_rows
from .sums import UtilityState, es_bins, es_values, ps_values
from .weighting import cluster_weights


class RowIndex(Mapping[int, int]):
    """place id -> row of the view, over the ids in ascending order (the map's id order)."""

    def __init__(self, place_ids: np.ndarray) -> None:
        self._ids = np.asarray(place_ids, np.int64)
        self._sorted = bool(np.all(np.diff(self._ids) > 0))
        self._order = None if self._sorted else np.argsort(self._ids, kind="stable")

    def _find(self, place_id: int) -> int | None:
        keys = self._ids if self._sorted else self._ids[self._order]
        i = int(np.searchsorted(keys, place_id))
        if i == len(keys) or keys[i] != place_id:
            return None
        return i if self._sorted else int(self._order[i])

    def __getitem__(self, place_id: int) -> int:
        row = self._find(int(place_id))
        if row is None:
            raise KeyError(place_id)
        return row

    def __contains__(self, place_id: object) -> bool:
        return isinstance(place_id, int | np.integer) and self._find(int(place_id)) is not None

    def __iter__(self) -> Iterator[int]:
        return iter(int(p) for p in self._ids)

    def __len__(self) -> int:
        return len(self._ids)

    def rows(self, place_ids) -> np.ndarray:
        """Rows of many ids at once (each must be in the view)."""
        return np.array([self[int(p)] for p in place_ids], np.int64)


class PsSource(Protocol):
    """PS values of places estimated when asked (`estimator.FreshEstimates`)."""

    def ps(self, rows: np.ndarray) -> np.ndarray:
        """(B, K) PS values of the places at `rows`, as `sums.ps_values` gives them: 0 for absent
        clusters, nan for every cluster of a place without negatives."""
        ...


@dataclass
class UtilityView:
    """One snapshot of a map's utility, row i describing place `place_ids[i]`.

    place_ids, traverse_ids, seq_index: (N,) int64; positions: (N, 2) float64; presence: (N, K) bool;
    ps: (N, K) float32 PS values (nan without negatives); es: (K,) float64; es_high: (K,) bool.
    With a `source`, the rows of `ps` are the stored estimates until a reader asks for them (`ps_of`).
    """

    place_ids: np.ndarray
    traverse_ids: np.ndarray
    seq_index: np.ndarray
    positions: np.ndarray
    presence: np.ndarray
    ps: np.ndarray
    es: np.ndarray
    es_high: np.ndarray
    row: RowIndex
    source: PsSource | None = None
    _fresh: np.ndarray | None = field(default=None, init=False, repr=False)  # rows read from `source`

    @classmethod
    def build(
        cls,
        place_ids: np.ndarray,
        traverse_ids: np.ndarray,
        seq_index: np.ndarray,
        positions: np.ndarray,
        presence: np.ndarray,
        state: UtilityState,
        source: PsSource | None = None,
    ) -> UtilityView:
        """Values and bins from the persisted sums; an empty map has every cluster in the high bin."""
        es = es_values(state)
        high = es_bins(es) if state.n else np.ones(len(es), bool)
        return cls(
            place_ids,
            traverse_ids,
            seq_index,
            positions,
            presence,
            ps_values(state).astype(np.float32),
            es,
            high,
            RowIndex(place_ids),
            source,
        )

    def __len__(self) -> int:
        return len(self.place_ids)

    def ps_of(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows), K) float32 PS values of the places at `rows`, from the source where there is one."""
        rows = np.asarray(rows, np.int64).reshape(-1)
        if self.source is not None:
            if self._fresh is None:
                self._fresh = np.zeros(len(self), bool)
            due = np.unique(rows[~self._fresh[rows]])
            if len(due):
                self.ps[due] = self.source.ps(due)
                self._fresh[due] = True
        return self.ps[rows]

    def rankings(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows), K) the clusters of the places at `rows` by decreasing PS utility."""
        rows = np.asarray(rows, np.int64).reshape(-1)
        return ps_ranking(self.ps_of(rows), self.presence[rows])

    def ranking(self, i: int) -> np.ndarray:
        return self.rankings(np.array([i]))[0]

    def kept(
        self, rows: np.ndarray, mode: str, top_x: int | None = None, clusters: tuple[int, ...] = ()
    ) -> np.ndarray:
        """(len(rows), K) bool: the clusters whose keypoints the places at `rows` keep under a mode."""
        rows = np.asarray(rows, np.int64).reshape(-1)
        ranks = self.rankings(rows)
        return select_clusters_rows(mode, ranks, self.presence[rows], self.es_high, top_x, clusters)

    def kept_masks(self, mode: str, top_x: int | None = None, clusters: tuple[int, ...] = ()) -> np.ndarray:
        """(N, K) bool: the clusters whose keypoints each place keeps under a selection mode."""
        out = np.zeros(self.presence.shape, bool)
        for r0 in range(0, len(self), 65536):  # blocks keep the rankings' temporaries small
            rows = np.arange(r0, min(len(self), r0 + 65536))
            out[rows] = self.kept(rows, mode, top_x, clusters)
        return out

    def weights(self, rows: np.ndarray, mode: str, power: float) -> np.ndarray | None:
        """(len(rows), K) the cluster weights of a soft mode's inliers at `rows`; None for a hard mode."""
        if mode not in SOFT_CUTS:
            return None
        return cluster_weights(self.ps_of(rows), power)
