"""The plain data that flows out of the models, and the cluster maps that route keypoints to clusters.

Arrays only: no torch, no database, so the store, the overlays and the tools import it without the models.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import WORK_SIZE


@dataclass
class GlobalDescription:
    """One image seen by a VLAD encoder.

    vlad: (K*D,) float32, intra-normalised per cluster, then globally L2-normalised (the retrieval vector).
    residuals: (K, D) float32 raw residual sums V_K, before any normalisation.
    presence: (K,) bool, cluster K owns at least one feature cell.
    assignment: (h, w) int16 hard (argmax) cluster of each feature cell, 30x40 at 640x480.
    """

    vlad: np.ndarray
    residuals: np.ndarray
    presence: np.ndarray
    assignment: np.ndarray


@dataclass
class LocalFeatures:
    """Keypoints of one image at working resolution.

    keypoints: (N, 2) float32 x, y in pixels; descriptors: (N, D) float32; scores: (N,) float32.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    def subset(self, mask_or_index: np.ndarray) -> LocalFeatures:
        return LocalFeatures(
            self.keypoints[mask_or_index], self.descriptors[mask_or_index], self.scores[mask_or_index]
        )


@dataclass
class MatchResult:
    """Correspondences between a query (index 0) and a reference (index 1).

    matches: (M, 2) int64 indices into the query's and the reference's keypoints.
    inliers: (M,) bool, geometrically verified (RANSAC homography, or the learned matcher's own filter).
    """

    matches: np.ndarray
    inliers: np.ndarray

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())

    @classmethod
    def empty(cls) -> MatchResult:
        return cls(np.zeros((0, 2), np.int64), np.zeros((0,), bool))


def upsample_assignment(assignment: np.ndarray, size: tuple[int, int] = WORK_SIZE) -> np.ndarray:
    """(h, w) cluster map -> (H, W) int16 by nearest neighbour, size = (W, H): the per-pixel cluster."""
    h, w = assignment.shape
    width, height = size
    rows = np.minimum((np.arange(height) * h) // height, h - 1)
    cols = np.minimum((np.arange(width) * w) // width, w - 1)
    return np.asarray(assignment, np.int16)[rows[:, None], cols[None, :]]


def keypoint_clusters(
    keypoints: np.ndarray, assignment: np.ndarray, image_size: tuple[int, int] = WORK_SIZE
) -> np.ndarray:
    """The cluster of the feature cell each (x, y) pixel keypoint falls in -> (N,) int16.

    Keypoints on or beyond the border take the nearest border cell.
    """
    h, w = assignment.shape
    width, height = image_size
    keypoints = np.asarray(keypoints, np.float64).reshape(-1, 2)
    cols = np.clip(np.floor(keypoints[:, 0] * w / width), 0, w - 1).astype(np.int64)
    rows = np.clip(np.floor(keypoints[:, 1] * h / height), 0, h - 1).astype(np.int64)
    return np.asarray(assignment, np.int16)[rows, cols]
