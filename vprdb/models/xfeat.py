"""XFeat's sparse keypoints from its dense maps: kornia's `XFeat.detectAndCompute` rules, fewer dense passes.

The dense steps (descriptor normalisation, heatmap) join the backbone in `XFeatMaps`, compiled as one.

kornia finds the keypoints with a dense 5x5 NMS over the full-resolution heatmap (307k positions at
640x480) and then a threshold; here the threshold comes first and only the few thousand positions above
it are compared with their 24 neighbours, which gives the same set in the same (row-major) order. The
rest is kornia's: the detection threshold, strict maxima with the 2-pixel border strip excluded, scores
= heatmap x bilinear reliability, top-k, bicubic descriptors from the L2-normalised map, L2-normalised,
and keypoints at the pixel centre of the resize to multiples of 32.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from kornia.feature.xfeat import InterpolateSparse2d, XFeat
from torch import nn

NMS_RADIUS = 2  # kornia's 5x5 window
_SPAN = range(-NMS_RADIUS, NMS_RADIUS + 1)
_OFFSETS = [(dy, dx) for dy in _SPAN for dx in _SPAN if (dy, dx) != (0, 0)]

_bilinear = InterpolateSparse2d("bilinear")
_bicubic = InterpolateSparse2d("bicubic")


def resize_to_32(image: torch.Tensor) -> tuple[torch.Tensor, float, float]:
    """kornia's input resize to multiples of 32 and the (rh, rw) ratios; no copy when already a multiple."""
    h, w = image.shape[-2:]
    h32, w32 = XFeat._resized_size(h, w)
    if (h32, w32) != (h, w):
        image = F.interpolate(image, (h32, w32), mode="bilinear", align_corners=False)
    return image, h / h32, w / w32


def strict_maxima(heat: torch.Tensor, threshold: float) -> torch.Tensor:
    """(H, W) heatmap -> (N, 2) int64 (x, y), row-major: above `threshold` and above all 24 neighbours.

    The same positions as kornia's `nms2d(heat, (5, 5), mask_only=True) & (heat > threshold)`: the
    2-pixel border strip, whose window runs off the map, never qualifies, nor does a tied maximum.
    In numpy, one neighbour at a time over the shrinking candidate set: small single-threaded steps,
    which on a busy 2-core CPU do not wait on a second torch thread.
    """
    height, width = heat.shape
    r = NMS_RADIUS
    values = heat.numpy()
    ys, xs = np.nonzero(values[r : height - r, r : width - r] > threshold)
    index = (ys + r) * width + (xs + r)
    flat = values.reshape(-1)
    peak = flat[index]
    for dy, dx in _OFFSETS:
        strict = peak > flat[index + (dy * width + dx)]
        index, peak = index[strict], peak[strict]
    return torch.from_numpy(np.stack([index % width, index // width], -1).astype(np.int64))


class XFeatMaps(nn.Module):
    """XFeatModel and the dense half of kornia's post-processing, one graph for the runtime to compile.

    Outputs the L2-normalised descriptor map (B, 64, H/8, W/8), the full-resolution keypoint heatmap
    (B, 1, H, W) and the reliability map (B, 1, H/8, W/8), with kornia's own functions. In the runtime
    these dense steps run on its threads; in torch, on a busy 2-core CPU, they stalled on the second
    torch thread (keypoint selection 43 ms on 2 threads against 11 on 1).
    """

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        feats, logits, reliability = self.net(x)
        return F.normalize(feats, dim=1), XFeat._get_kpts_heatmap(logits), reliability


def select(
    dense: torch.Tensor,
    heat: torch.Tensor,
    reliability: torch.Tensor,
    top_k: int,
    threshold: float,
    ratio: tuple[float, float],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One image's `XFeatMaps` -> keypoints (N, 2) in input pixels, descriptors (N, 64), scores (N,).

    `ratio` is (rh, rw) of `resize_to_32`; the N <= top_k keypoints come best first, scores above 0.
    """
    height, width = heat.shape[-2:]
    pos = strict_maxima(heat[0, 0], threshold)[None]  # (1, N, 2)
    peak = heat[0, 0, pos[0, :, 1], pos[0, :, 0]]  # kornia's nearest sampling at an integer pixel
    scores = (peak * _bilinear(reliability, pos, height, width).squeeze(-1)).float()
    scores, order = torch.topk(scores, k=min(top_k, scores.shape[-1]), dim=-1, largest=True, sorted=True)
    pos = pos[:, order[0]]
    descriptors = F.normalize(_bicubic(dense, pos, height, width), dim=-1)
    rh, rw = ratio
    keypoints = (pos + 0.5) * torch.tensor([rw, rh]) - 0.5
    rows = torch.nonzero(scores[0] > 0).squeeze(-1)
    return keypoints[0][rows], descriptors[0][rows], scores[0][rows]
