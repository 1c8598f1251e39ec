"""The map's utility as a reader sees it: ES values and bins, PS values and rankings, one row per place."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .selection import ps_ranking, select_clusters
from .sums import UtilityState, es_bins, es_values, ps_values


@dataclass
class UtilityView:
    """One snapshot of a map's utility, row i describing place `place_ids[i]`.

    place_ids, traverse_ids, seq_index: (N,) int64; positions: (N, 2) float64; presence: (N, K) bool;
    ps: (N, K) float64 PS values (nan without negatives); es: (K,) float64; es_high: (K,) bool.
    """

    place_ids: np.ndarray
    traverse_ids: np.ndarray
    seq_index: np.ndarray
    positions: np.ndarray
    presence: np.ndarray
    ps: np.ndarray
    es: np.ndarray
    es_high: np.ndarray
    row: dict[int, int]

    @classmethod
    def build(
        cls,
        place_ids: np.ndarray,
        traverse_ids: np.ndarray,
        seq_index: np.ndarray,
        positions: np.ndarray,
        presence: np.ndarray,
        state: UtilityState,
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
            ps_values(state),
            es,
            high,
            {int(p): i for i, p in enumerate(place_ids)},
        )

    def __len__(self) -> int:
        return len(self.place_ids)

    def ranking(self, i: int) -> np.ndarray:
        return ps_ranking(self.ps[i], self.presence[i])

    def kept_masks(self, mode: str, top_x: int | None = None, clusters: tuple[int, ...] = ()) -> np.ndarray:
        """(N, K) bool: the clusters whose keypoints each place keeps under a selection mode."""
        out = np.zeros(self.presence.shape, bool)
        for i in range(len(self.place_ids)):
            out[i] = select_clusters(
                mode, self.ranking(i), self.presence[i], self.es_high, top_x=top_x, clusters=clusters
            )
        return out
