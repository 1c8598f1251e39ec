"""VLAD maths shared by every global encoder, and the encoder base class that fits its vocabulary.

Features are cells of a backbone map (B, D, h, w), each L2-normalised. A cell is hard-assigned to one
cluster (HEAPUtil replaces NetVLAD's soft assignment by its argmax); V_K is the sum of the residuals
x - c_K of the cells assigned to K; the VLAD vector is V intra-normalised per cluster, then L2-normalised.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from ..clustering import fit_kmeans
from ..errors import VprdbError
from ..types import GlobalDescription


def nearest_centroid(cells: torch.Tensor, centroids: torch.Tensor) -> torch.Tensor:
    """(B, N, D) cells, (K, D) centroids -> (B, N) int64 index of the nearest centroid (L2)."""
    # ||x - c||^2 = ||x||^2 - 2 x.c + ||c||^2; the first term does not change the argmin.
    scores = 2 * cells @ centroids.T - (centroids**2).sum(-1)
    return scores.argmax(-1)


def residual_sums(cells: torch.Tensor, weights: torch.Tensor, centroids: torch.Tensor) -> torch.Tensor:
    """V_K = sum_i w_iK (x_i - c_K) for (B, N, D) cells, (B, N, K) weights, (K, D) centroids -> (B, K, D).

    Hard assignment: the weights are one-hot; soft (NetVLAD's own vector): a softmax over K.
    """
    return weights.transpose(1, 2) @ cells - weights.sum(1)[..., None] * centroids


def vlad_vector(residuals: torch.Tensor) -> torch.Tensor:
    """(B, K, D) residual sums -> (B, K*D): intra-normalised per cluster, then globally L2-normalised.

    An absent cluster's slice stays zero.
    """
    intra = F.normalize(residuals, p=2, dim=-1)
    return F.normalize(intra.flatten(1), p=2, dim=-1)


def aggregate(
    features: torch.Tensor,
    assignment: torch.Tensor,
    centroids: torch.Tensor,
    weights: torch.Tensor | None = None,
) -> list[GlobalDescription]:
    """Describe each image of (B, D, h, w) features with its (B, h, w) hard assignment.

    `weights` (B, N, K) replace the one-hot assignment in the residual sums (NetVLAD's soft vector);
    presence and the cluster map always come from the hard assignment.
    """
    b, d, h, w = features.shape
    k = centroids.shape[0]
    cells = features.flatten(2).transpose(1, 2)  # (B, N, D)
    onehot = F.one_hot(assignment.flatten(1), k).to(cells.dtype)  # (B, N, K)
    residuals = residual_sums(cells, onehot if weights is None else weights, centroids)
    vlad = vlad_vector(residuals)
    presence = onehot.sum(1) > 0
    return [
        GlobalDescription(
            vlad=vlad[i].cpu().numpy().astype(np.float32),
            residuals=residuals[i].cpu().numpy().astype(np.float32),
            presence=presence[i].cpu().numpy(),
            assignment=assignment[i].cpu().numpy().astype(np.int16),
        )
        for i in range(b)
    ]


def as_image_batch(images: Any) -> np.ndarray:
    """Check the (B, H, W, 3) uint8 RGB contract of `features`; a single (H, W, 3) image is accepted."""
    images = np.asarray(images)
    if images.ndim == 3:
        images = images[None]
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise VprdbError(f"images must be (B, H, W, 3) uint8 RGB (got {images.shape} {images.dtype})")
    return images


class VLADEncoder:
    """What every global encoder shares: config merging, the vocabulary, and features -> VLAD.

    A subclass sets `feature_dim`, implements `_backbone(x) -> (B, D, h, w)` for a normalised
    (B, 3, H, W) float tensor, and may override `_assign` (nearest centroid by default).
    """

    default_conf: dict[str, Any] = {
        "num_clusters": 16,
        "weights": None,  # a weights file; None: the carrier package's
        "device": "cpu",
        # Images per forward pass. On CPU a batch is slower per image (EfficientNet-Lite0 at 640x480 on
        # a 2-core x86_64 CPU: 73 / 100 / 110 / 160 ms an image at 1 / 2 / 4 / 8), as the
        # activations of several images no longer fit in cache; results do not depend on it.
        "batch_size": 1,
        "max_vocabulary_cells": 100_000,
        "kmeans_iterations": 50,
    }
    needs_vocabulary = True
    mean = (0.485, 0.456, 0.406)  # ImageNet RGB statistics on [0, 1]
    std = (0.229, 0.224, 0.225)
    feature_dim: int

    def __init__(self, name: str, **conf: Any) -> None:
        unknown = set(conf) - set(self.default_conf)
        if unknown:
            known = ", ".join(self.default_conf)
            raise VprdbError(f"{name}: unknown settings {', '.join(sorted(unknown))}; known: {known}")
        self.name = name
        self.conf = {**self.default_conf, **conf}
        self.num_clusters = int(self.conf["num_clusters"])
        self.device = torch.device(self.conf["device"])
        self._centroids: torch.Tensor | None = None

    @property
    def vocabulary(self) -> np.ndarray | None:
        return None if self._centroids is None else self._centroids.cpu().numpy()

    def set_vocabulary(self, centroids: np.ndarray) -> None:
        centroids = np.asarray(centroids, np.float32)
        if centroids.shape != (self.num_clusters, self.feature_dim):
            raise VprdbError(
                f"{self.name}: vocabulary must be ({self.num_clusters}, {self.feature_dim}) "
                f"(got {centroids.shape})"
            )
        self._centroids = torch.from_numpy(centroids.copy()).to(self.device)

    def fit_vocabulary(self, cells: np.ndarray, seed: int = 0) -> np.ndarray:
        """k-means on (M, D) L2-normalised feature cells; sets and returns the (K, D) centroids."""
        cells = np.asarray(cells, np.float32)
        if cells.ndim != 2 or cells.shape[1] != self.feature_dim:
            raise VprdbError(
                f"{self.name}: vocabulary cells must be (M, {self.feature_dim}) (got {cells.shape})"
            )
        centroids = fit_kmeans(
            cells, self.num_clusters, seed, self.conf["max_vocabulary_cells"], self.conf["kmeans_iterations"]
        )
        self.set_vocabulary(centroids)
        return centroids

    @torch.inference_mode()
    def features(self, images: np.ndarray) -> np.ndarray:
        """(B, H, W, 3) uint8 RGB -> (B, D, H/16, W/16) float32 cells, each L2-normalised."""
        images = as_image_batch(images)
        mean = torch.tensor(self.mean, device=self.device).view(1, 3, 1, 1)
        std = torch.tensor(self.std, device=self.device).view(1, 3, 1, 1)
        out = []
        for start in range(0, len(images), self.conf["batch_size"]):
            x = torch.from_numpy(images[start : start + self.conf["batch_size"]]).to(self.device)
            x = (x.permute(0, 3, 1, 2).float() / 255.0 - mean) / std
            out.append(F.normalize(self._backbone(x), p=2, dim=1).float().cpu())
        return torch.cat(out).numpy()

    def _backbone(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _assign(self, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(B, N, D) cells -> (B, N) hard assignment, and optional (B, N, K) residual weights."""
        return nearest_centroid(cells, self._centroids), None

    @torch.inference_mode()
    def describe(self, features: np.ndarray) -> list[GlobalDescription]:
        """VLAD of (B, D, h, w) features from `features`, with the current vocabulary."""
        if self._centroids is None:
            raise VprdbError(f"{self.name}: no vocabulary yet; fit_vocabulary or set_vocabulary first")
        features = np.asarray(features, np.float32)
        if features.ndim != 4 or features.shape[1] != self.feature_dim:
            raise VprdbError(
                f"{self.name}: features must be (B, {self.feature_dim}, h, w) (got {features.shape})"
            )
        x = torch.from_numpy(features).to(self.device)
        b, _, h, w = x.shape
        assignment, weights = self._assign(x.flatten(2).transpose(1, 2))
        return aggregate(x, assignment.view(b, h, w), self._centroids, weights)

    def encode(self, images: np.ndarray) -> list[GlobalDescription]:
        return self.describe(self.features(images))
