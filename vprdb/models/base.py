"""The plain data that flows out of the models: arrays only, no torch, no database."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
