"""The plain values that go into and come out of a map (numpy arrays and scalars, no SQL)."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

import numpy as np

from ..types import GlobalDescription, LocalFeatures


@dataclass
class PlaceRecord:
    """One place to store: its image, position, descriptions and its own utility sums."""

    traverse_id: int
    seq_index: int
    image_jpeg: bytes
    original_path: str
    sha256: str
    x: float | None
    y: float | None
    lat: float | None
    lon: float | None
    timestamp: float | None
    description: GlobalDescription
    features: LocalFeatures
    keypoint_clusters: np.ndarray  # (N,) int, cluster of each keypoint
    ps_sum: np.ndarray  # (K,) float64
    neg_count: int
    sample_rank: int | None = None  # the sampled estimator's reservoir order (content_rank of sha256)
    estimated_at: int | None = None  # sampled: the map size its PS estimate was made at


@dataclass
class UtilityRows:
    """What the utility maths needs of places, in place-id order."""

    place_ids: np.ndarray  # (N,) int64
    traverse_ids: np.ndarray  # (N,) int64
    seq_index: np.ndarray  # (N,) int64
    positions: np.ndarray  # (N, 2) float64 x, y; NaN where absent
    presence: np.ndarray  # (N, K) bool
    vlad: np.ndarray  # (N, K*D) float32
    residuals: np.ndarray  # (N, K, D) float32
    ps_sum: np.ndarray  # (N, K) float64
    neg_count: np.ndarray  # (N,) int64

    def __len__(self) -> int:
        return int(self.place_ids.shape[0])


@dataclass
class PlaceIndex:
    """Every place as the sampled estimator needs it at start: ids, positions, reservoir ranks and
    the map size each estimate was made at."""

    place_ids: np.ndarray  # (N,) int64
    positions: np.ndarray  # (N, 2) float64
    ranks: np.ndarray  # (N,) int64
    estimated_at: np.ndarray  # (N,) int64, 0 where none (the exact engine)


@dataclass
class TraverseInfo:
    id: int
    name: str
    conditions: str
    created_at: datetime
    place_count: int


@dataclass
class PlaceInfo:
    id: int
    traverse_id: int
    traverse: str
    seq_index: int
    x: float | None
    y: float | None
    lat: float | None
    lon: float | None
    timestamp: float | None
    original_path: str
    sha256: str
    num_keypoints: int
