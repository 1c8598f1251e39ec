"""SuperPoint (DeTone et al., CVPRW 2018) for users who own MagicLeap's `superpoint_v1.pth`.

Written here in plain torch in the released key layout (conv1a .. conv4b, convPa/convPb, convDa/convDb),
with the post-processing of the HEAPUtil pipeline: NMS radius 3, threshold 0.005, 4 px border, top 2048.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import VprdbError
from ..types import LocalFeatures
from .extractors import TorchExtractor, to_features
from .weights import load_into, load_weights

CELL = 8  # the detector head predicts one 8x8 cell (+ a dustbin) per output position


class SuperPointNet(nn.Module):
    """The shared VGG-style encoder and the detector / descriptor heads, as released by MagicLeap."""

    def __init__(self, descriptor_dim: int = 256) -> None:
        super().__init__()
        c1, c2, c3, c4, c5 = 64, 64, 128, 128, 256
        self.conv1a = nn.Conv2d(1, c1, 3, padding=1)
        self.conv1b = nn.Conv2d(c1, c1, 3, padding=1)
        self.conv2a = nn.Conv2d(c1, c2, 3, padding=1)
        self.conv2b = nn.Conv2d(c2, c2, 3, padding=1)
        self.conv3a = nn.Conv2d(c2, c3, 3, padding=1)
        self.conv3b = nn.Conv2d(c3, c3, 3, padding=1)
        self.conv4a = nn.Conv2d(c3, c4, 3, padding=1)
        self.conv4b = nn.Conv2d(c4, c4, 3, padding=1)
        self.convPa = nn.Conv2d(c4, c5, 3, padding=1)
        self.convPb = nn.Conv2d(c5, CELL * CELL + 1, 1)
        self.convDa = nn.Conv2d(c4, c5, 3, padding=1)
        self.convDb = nn.Conv2d(c5, descriptor_dim, 1)

    def forward(self, gray: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 1, H, W) in [0, 1] -> detector logits (B, 65, H/8, W/8), unit descriptors (B, D, H/8, W/8)."""
        x = gray
        stages = [(self.conv1a, self.conv1b), (self.conv2a, self.conv2b), (self.conv3a, self.conv3b)]
        for conv_a, conv_b in stages:
            x = F.max_pool2d(F.relu(conv_b(F.relu(conv_a(x)))), 2)
        x = F.relu(self.conv4b(F.relu(self.conv4a(x))))
        logits = self.convPb(F.relu(self.convPa(x)))
        descriptors = F.normalize(self.convDb(F.relu(self.convDa(x))), dim=1)
        return logits, descriptors


def cell_logits_to_heatmap(logits: torch.Tensor) -> torch.Tensor:
    """(B, 65, h, w) logits -> (B, 8h, 8w) keypoint probability per pixel (the dustbin dropped)."""
    b, _, h, w = logits.shape
    prob = logits.softmax(1)[:, :-1]
    return prob.reshape(b, CELL, CELL, h, w).permute(0, 3, 1, 4, 2).reshape(b, h * CELL, w * CELL)


def suppress_non_maxima(scores: torch.Tensor, radius: int) -> torch.Tensor:
    """Zero all but the local maxima of (B, H, W) scores in a (2r+1)^2 window.

    Two more rounds recover the maxima that only the window of a stronger, suppressed neighbour hid,
    as MagicLeap's fast NMS does.
    """

    def pool(x: torch.Tensor) -> torch.Tensor:
        return F.max_pool2d(x[:, None], 2 * radius + 1, stride=1, padding=radius)[:, 0]

    keep = scores == pool(scores)
    for _ in range(2):
        covered = pool(keep.float()) > 0
        rest = torch.where(covered, torch.zeros_like(scores), scores)
        keep = keep | ((rest == pool(rest)) & ~covered)
    return torch.where(keep, scores, torch.zeros_like(scores))


def sample_descriptors(keypoints: torch.Tensor, descriptors: torch.Tensor) -> torch.Tensor:
    """Bilinear descriptors (N, D) at pixel keypoints (N, 2) from a (1, D, h, w) map at stride 8.

    A map cell's value sits at the centre of its 8x8 pixel block, hence the half-cell shift.
    """
    _, _, h, w = descriptors.shape
    scale = keypoints.new_tensor([w * CELL - CELL / 2 - 0.5, h * CELL - CELL / 2 - 0.5])
    grid = (keypoints - CELL / 2 + 0.5) / scale * 2 - 1
    sampled = F.grid_sample(descriptors, grid[None, None], mode="bilinear", align_corners=True)
    return F.normalize(sampled[0, :, 0].t(), dim=1)


class SuperPointExtractor(TorchExtractor):
    """SuperPoint from a user's MagicLeap `superpoint_v1.pth`; 256-D descriptors."""

    default_conf: ClassVar[dict[str, Any]] = {
        "max_keypoints": 2048,
        "keypoint_threshold": 0.005,
        "nms_radius": 3,
        "remove_borders": 4,
        "weights": None,  # required: path to superpoint_v1.pth
    }
    descriptor_dim = 256

    def _build(self) -> nn.Module:
        path = self.conf["weights"]
        if not path:
            raise VprdbError(
                f"{self.name}: needs weights=PATH to MagicLeap's superpoint_v1.pth (not shipped)"
            )
        model = SuperPointNet(self.descriptor_dim)
        load_into(model, load_weights(path), path)
        return model

    def _forward(self, image: torch.Tensor) -> LocalFeatures:
        # image: (1, 3, H, W) in [0, 1]; the network was trained on grayscale
        gray = (image * image.new_tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)).sum(1, keepdim=True)
        logits, dense = self.model(gray)
        heat = suppress_non_maxima(cell_logits_to_heatmap(logits), self.conf["nms_radius"])[0]
        border = self.conf["remove_borders"]
        if border > 0:
            heat[:border] = 0
            heat[-border:] = 0
            heat[:, :border] = 0
            heat[:, -border:] = 0
        ys, xs = torch.nonzero(heat > self.conf["keypoint_threshold"], as_tuple=True)
        scores = heat[ys, xs]
        top = torch.argsort(scores, descending=True, stable=True)[: self.max_keypoints]
        keypoints = torch.stack([xs[top], ys[top]], 1).float()
        return to_features(keypoints, sample_descriptors(keypoints, dense), scores[top])
