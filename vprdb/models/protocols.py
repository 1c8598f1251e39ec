"""What the pipeline, the evaluation and the tools ask of a model: the seams `get_encoder`,
`get_extractor` and `get_matcher` return. Torch-free, so callers can name the types without the models.

Images are RGB uint8 numpy arrays at working resolution (640x480 by default); K is the number of
clusters, D a descriptor's dimension.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ..config import WORK_SIZE
from ..types import GlobalDescription, LocalFeatures, MatchResult


class GlobalEncoder(Protocol):
    """A VLAD encoder: backbone feature cells, a K-cluster vocabulary over them, one description per image.

    A map fits the vocabulary once on its own cells (`fit_vocabulary`) and stores it; whoever opens the
    map gives it back (`set_vocabulary`) before describing.
    """

    # False: the centroids come with the weights (netvlad-vgg16) and fit_vocabulary refuses.
    needs_vocabulary: bool

    @property
    def vocabulary(self) -> np.ndarray | None:
        """(K, D) float32 centroids; None before one is fitted or set."""

    def set_vocabulary(self, centroids: np.ndarray) -> None:
        """Use (K, D) centroids, e.g. a map's stored ones."""

    def fit_vocabulary(self, cells: np.ndarray, seed: int = 0) -> np.ndarray:
        """Seeded k-means on (M, D) float32 L2-normalised cells; sets and returns the (K, D) centroids."""

    def features(self, images: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) uint8 RGB -> (B, D, H/16, W/16) float32 cells, each L2-normalised over D.

        30x40 cells at 640x480. A single (H, W, 3) image is taken as a batch of one.
        """

    def describe(self, features: np.ndarray) -> list[GlobalDescription]:
        """(B, D, h, w) cells from `features` -> B descriptions with the current vocabulary.

        Each: vlad (K*D,) float32, residuals (K, D) float32, presence (K,) bool, assignment (h, w) int16.
        """

    def encode(self, images: np.ndarray) -> list[GlobalDescription]:
        """(B, H, W, 3) uint8 RGB -> B descriptions: `describe(features(images))`."""


class Extractor(Protocol):
    """A local feature extractor; `extract` keeps no per-call state, so one instance may serve threads."""

    descriptor_dim: int  # D

    def extract(self, image: np.ndarray) -> LocalFeatures:
        """(H, W, 3) uint8 RGB -> N <= max_keypoints keypoints of that image, strongest first.

        keypoints (N, 2) float32 x, y in the image's pixels; descriptors (N, D) float32, L2-normalised;
        scores (N,) float32.
        """


class Matcher(Protocol):
    """Verifies a query against a reference. `match` keeps no per-call state: one instance may verify
    several candidates at once from different threads."""

    def match(
        self, q: LocalFeatures, r: LocalFeatures, image_size: tuple[int, int] = WORK_SIZE
    ) -> MatchResult:
        """q (N0 keypoints) and r (N1 keypoints, same D) of images of `image_size` = (W, H) pixels ->
        matches (M, 2) int64 indices into q's and r's keypoints, inliers (M,) bool.

        Descriptors may be float16 (as maps store them); M may be 0. A learned matcher refuses
        descriptors of another dimension than its weights'.
        """
