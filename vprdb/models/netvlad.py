"""NetVLAD VGG16 from a user's pytorch-NetVlad checkpoint (the global model of the HEAPUtil paper).

Key layout, as the paper's code saves it: `encoder.<i>.weight/bias` for the VGG16 `features` stack up to
conv5_3 (its last ReLU and max-pool removed), `pool.centroids` (K, 512), `pool.conv.weight`
(K, 512, 1, 1) and `pool.conv.bias` with vladv2; possibly wrapped as {"state_dict": ...}.
The cluster map is the argmax of the soft-assignment conv; V_K uses the checkpoint's centroids.
"""

from __future__ import annotations

import argparse
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import VprdbError
from .vlad import VLADEncoder

# VGG16 `features` up to conv5_3: channels of each 3x3 conv, "M" a 2x2 max-pool.
VGG16_CONV5 = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512]


def vgg16_conv5() -> nn.Sequential:
    """torchvision's `vgg16().features[:-2]` in plain torch: same indices, hence same state_dict keys."""
    layers: list[nn.Module] = []
    channels = 3
    for v in VGG16_CONV5:
        if v == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            layers += [nn.Conv2d(channels, v, kernel_size=3, padding=1), nn.ReLU(inplace=True)]
            channels = v
    return nn.Sequential(*layers[:-1])  # conv5_3 without its ReLU


def read_checkpoint(path: Path) -> dict[str, torch.Tensor]:
    """The state dict of a pytorch-NetVlad checkpoint, without DataParallel's `module.` prefixes."""
    if not path.is_file():
        raise VprdbError(f"NetVLAD checkpoint {path} does not exist")
    # pytorch-NetVlad saves argparse flags and numpy scores beside the weights; allow just those
    # (numpy scalars under their numpy 2 and numpy 1 names).
    scalar = np._core.multiarray.scalar
    safe = [
        argparse.Namespace,
        np.dtype,
        np.dtypes.Float64DType,
        np.dtypes.Float32DType,
        scalar,
        (scalar, "numpy.core.multiarray.scalar"),
    ]
    try:
        with torch.serialization.safe_globals(safe):
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, pickle.UnpicklingError, EOFError) as e:
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise VprdbError(f"cannot read NetVLAD checkpoint {path}: {reason}") from e
    state = ckpt.get("state_dict", ckpt) if isinstance(ckpt, dict) else None
    if not isinstance(state, dict):
        raise VprdbError(f"NetVLAD checkpoint {path} holds no state dict")
    return {k.replace("module.", ""): v for k, v in state.items() if isinstance(v, torch.Tensor)}


class NetVLADPool(nn.Module):
    """The checkpoint's `pool`: soft-assignment 1x1 conv and centroids."""

    def __init__(self, num_clusters: int, dim: int, bias: bool) -> None:
        super().__init__()
        self.conv = nn.Conv2d(dim, num_clusters, kernel_size=1, bias=bias)
        self.centroids = nn.Parameter(torch.zeros(num_clusters, dim))


class NetVLADModel(nn.Module):
    def __init__(self, num_clusters: int, bias: bool) -> None:
        super().__init__()
        self.encoder = vgg16_conv5()
        self.pool = NetVLADPool(num_clusters, 512, bias)


def load_netvlad(path: Path, num_clusters: int) -> NetVLADModel:
    state = read_checkpoint(path)
    centroids = state.get("pool.centroids")
    if centroids is None:
        raise VprdbError(f"NetVLAD checkpoint {path} lacks pool.centroids (not a pytorch-NetVlad model)")
    if centroids.shape[0] != num_clusters:
        raise VprdbError(
            f"NetVLAD checkpoint {path} has {centroids.shape[0]} clusters but {num_clusters} were asked for "
            f"(set num_clusters to {centroids.shape[0]})"
        )
    model = NetVLADModel(num_clusters, bias="pool.conv.bias" in state)
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    if missing:
        raise VprdbError(f"NetVLAD checkpoint {path} lacks {', '.join(missing[:3])} (needs the VGG16 layout)")
    for k, v in expected.items():
        if state[k].shape != v.shape:
            raise VprdbError(
                f"NetVLAD checkpoint {path}: {k} is {tuple(state[k].shape)}, VGG16 needs {tuple(v.shape)}"
            )
    model.load_state_dict({k: state[k].float() for k in expected})
    return model


class NetVLADVGG16(VLADEncoder):
    """get_encoder("netvlad-vgg16", weights="model_best.pth.tar", num_clusters=16).

    `soft_vlad`: build vlad and residuals from NetVLAD's softmax weights, as the official code's vector
    does; the cluster map and presence stay hard (argmax).
    """

    default_conf = {**VLADEncoder.default_conf, "soft_vlad": False}
    needs_vocabulary = False
    feature_dim = 512

    def __init__(self, name: str = "netvlad-vgg16", **conf: Any) -> None:
        super().__init__(name, **conf)
        if not self.conf["weights"]:
            raise VprdbError(f"{name} needs a pytorch-NetVlad checkpoint file (weights=PATH)")
        self.weights = Path(self.conf["weights"])
        self.net = load_netvlad(self.weights, self.num_clusters).eval().to(self.device)
        self.set_vocabulary(self.net.pool.centroids.detach().cpu().numpy())

    def fit_vocabulary(self, cells: np.ndarray, seed: int = 0) -> np.ndarray:
        raise VprdbError(f"{self.name} takes its centroids from the checkpoint {self.weights}; it fits none")

    def _backbone(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.encoder(x)

    def _assign(self, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        conv = self.net.pool.conv
        logits = F.linear(cells, conv.weight.flatten(1), conv.bias)  # the 1x1 conv on (B, N, D)
        return logits.argmax(-1), logits.softmax(-1) if self.conf["soft_vlad"] else None
