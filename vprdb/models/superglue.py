"""SuperGlue (Sarlin et al., CVPR 2020) for users who own MagicLeap's SuperGlue weights.

Plain torch in the released key layout (kenc, gnn, final_proj, bin_score). Settings follow the HEAPUtil
pipeline: 20 Sinkhorn iterations, match threshold 0.2, and no RANSAC afterwards (its matches are its inliers).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import VprdbError
from ..types import LocalFeatures
from .matchers import LearnedMatcher, normalized
from .weights import load_into, load_weights


def mlp(channels: list[int]) -> nn.Sequential:
    """1x1 Conv1d layers with BatchNorm + ReLU between them (not after the last)."""
    layers: list[nn.Module] = []
    for i in range(1, len(channels)):
        layers.append(nn.Conv1d(channels[i - 1], channels[i], 1, bias=True))
        if i < len(channels) - 1:
            layers += [nn.BatchNorm1d(channels[i]), nn.ReLU()]
    return nn.Sequential(*layers)


def normalize_keypoints(kpts: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """Pixels -> centred coordinates scaled by 0.7 x the longer image side, as SuperGlue was trained."""
    size = kpts.new_tensor(image_size)
    return (kpts - size / 2) / (size.max() * 0.7)


class KeypointEncoder(nn.Module):
    """Position (x, y) and detection score -> a descriptor-sized embedding added to the descriptor."""

    def __init__(self, dim: int, layers: list[int]) -> None:
        super().__init__()
        self.encoder = mlp([3, *layers, dim])
        nn.init.constant_(self.encoder[-1].bias, 0.0)

    def forward(self, kpts: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        return self.encoder(torch.cat([kpts.transpose(1, 2), scores[:, None]], dim=1))


class MultiHeadedAttention(nn.Module):
    """Attention whose channel c belongs to head c % heads (the released weights' layout)."""

    def __init__(self, num_heads: int, dim: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.merge = nn.Conv1d(dim, dim, 1)
        self.proj = nn.ModuleList([nn.Conv1d(dim, dim, 1) for _ in range(3)])

    def forward(self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        b = query.shape[0]
        q, k, v = (
            p(x).view(b, self.head_dim, self.num_heads, -1)
            for p, x in zip(self.proj, (query, key, value), strict=True)
        )
        # (B, D, H, N) -> (B, H, N, D) for the fused kernel, and back
        out = F.scaled_dot_product_attention(*(t.permute(0, 2, 3, 1) for t in (q, k, v)))
        out = out.permute(0, 3, 1, 2)
        return self.merge(out.reshape(b, self.head_dim * self.num_heads, -1))


class AttentionalPropagation(nn.Module):
    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.attn = MultiHeadedAttention(num_heads, dim)
        self.mlp = mlp([dim * 2, dim * 2, dim])
        nn.init.constant_(self.mlp[-1].bias, 0.0)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([x, self.attn(x, source, source)], dim=1))


class AttentionalGNN(nn.Module):
    """Alternating self- and cross-attention; each layer adds a residual update to both images."""

    def __init__(self, dim: int, layer_names: list[str]) -> None:
        super().__init__()
        self.names = layer_names
        self.layers = nn.ModuleList([AttentionalPropagation(dim, 4) for _ in layer_names])

    def forward(self, desc0: torch.Tensor, desc1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for layer, name in zip(self.layers, self.names, strict=True):
            src0, src1 = (desc1, desc0) if name == "cross" else (desc0, desc1)
            desc0, desc1 = desc0 + layer(desc0, src0), desc1 + layer(desc1, src1)
        return desc0, desc1


def log_optimal_transport(scores: torch.Tensor, alpha: torch.Tensor, iters: int) -> torch.Tensor:
    """Log-domain Sinkhorn over (B, M, N) scores with a dustbin row and column scored `alpha`.

    Returns the (B, M+1, N+1) log assignment; each real row and column carries unit mass, the dustbins
    the other side's count.
    """
    b, m, n = scores.shape
    couplings = torch.cat(
        [
            torch.cat([scores, alpha.expand(b, m, 1)], -1),
            torch.cat([alpha.expand(b, 1, n), alpha.expand(b, 1, 1)], -1),
        ],
        dim=1,
    )
    ms, ns = scores.new_tensor(float(m)), scores.new_tensor(float(n))
    norm = -(ms + ns).log()
    log_mu = torch.cat([norm.expand(m), ns.log()[None] + norm])[None].expand(b, -1)
    log_nu = torch.cat([norm.expand(n), ms.log()[None] + norm])[None].expand(b, -1)
    u, v = torch.zeros_like(log_mu), torch.zeros_like(log_nu)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(couplings + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(couplings + u[:, :, None], dim=1)
    return couplings + u[:, :, None] + v[:, None, :] - norm


def mutual_matches(log_assignment: torch.Tensor, threshold: float) -> torch.Tensor:
    """(M, 2) pairs that are each other's best real entry with probability above `threshold` (batch 0)."""
    inner = log_assignment[0, :-1, :-1]
    best0, idx0 = inner.max(1)
    idx1 = inner.argmax(0)
    rows = torch.arange(inner.shape[0])
    keep = (idx1[idx0] == rows) & (best0.exp() > threshold)
    return torch.stack([rows[keep], idx0[keep]], 1)


class SuperGlueNet(nn.Module):
    def __init__(self, dim: int = 256, encoder_layers: tuple[int, ...] = (32, 64, 128, 256), n_gnn: int = 9):
        super().__init__()
        self.dim = dim
        self.kenc = KeypointEncoder(dim, list(encoder_layers))
        self.gnn = AttentionalGNN(dim, ["self", "cross"] * n_gnn)
        self.final_proj = nn.Conv1d(dim, dim, 1, bias=True)
        self.bin_score = nn.Parameter(torch.tensor(1.0))

    def forward(self, data: dict[str, torch.Tensor], image_size: tuple[int, int], iters: int) -> torch.Tensor:
        """Batched (B, N, 2) keypoints, (B, N) scores, (B, N, D) descriptors -> log assignment."""
        desc0, desc1 = data["descriptors0"].transpose(1, 2), data["descriptors1"].transpose(1, 2)
        desc0 = desc0 + self.kenc(normalize_keypoints(data["keypoints0"], image_size), data["scores0"])
        desc1 = desc1 + self.kenc(normalize_keypoints(data["keypoints1"], image_size), data["scores1"])
        desc0, desc1 = self.gnn(desc0, desc1)
        mdesc0, mdesc1 = self.final_proj(desc0), self.final_proj(desc1)
        scores = torch.einsum("bdn,bdm->bnm", mdesc0, mdesc1) / self.dim**0.5
        return log_optimal_transport(scores, self.bin_score, iters)


class SuperGlueMatcher(LearnedMatcher):
    """SuperGlue for SuperPoint descriptors, from a user's MagicLeap weights file (outdoor or indoor)."""

    default_conf: ClassVar[dict[str, Any]] = {
        "extractor": "superpoint",
        "sinkhorn_iterations": 20,
        "match_threshold": 0.2,
        "ransac": False,
        "weights": None,  # required: path to superglue_outdoor.pth
    }

    def _build(self) -> nn.Module:
        if self.conf["extractor"] != "superpoint":
            raise VprdbError(
                f"{self.name}: only matches superpoint descriptors, not {self.conf['extractor']!r}"
            )
        path = self.conf["weights"]
        if not path:
            raise VprdbError(
                f"{self.name}: needs weights=PATH to MagicLeap's superglue_outdoor.pth (not shipped)"
            )
        net = SuperGlueNet()
        load_into(net, load_weights(path), path)
        return net

    def _pairs(self, q: LocalFeatures, r: LocalFeatures, image_size: tuple[int, int]) -> np.ndarray:
        if q.descriptors.shape[1] != self.net.dim or r.descriptors.shape[1] != self.net.dim:
            raise VprdbError(f"{self.name}: expects {self.net.dim}-D superpoint descriptors")
        data = {}
        for i, f in enumerate((q, r)):
            data[f"keypoints{i}"] = torch.from_numpy(np.ascontiguousarray(f.keypoints, np.float32))[None]
            data[f"descriptors{i}"] = torch.from_numpy(normalized(f.descriptors))[None]
            data[f"scores{i}"] = torch.from_numpy(np.ascontiguousarray(f.scores, np.float32))[None]
        log_assignment = self.net(data, tuple(image_size), int(self.conf["sinkhorn_iterations"]))
        return mutual_matches(log_assignment, float(self.conf["match_threshold"])).numpy().astype(np.int64)
