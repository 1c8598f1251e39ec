"""The compiled networks (vprdb/models/runtime.py) give PyTorch's answers; the runtime layer degrades safely.

Tolerances: both paths compute in float32 and differ only in the order of the sums (measured on GardensPoint
at 640x480 with OpenVINO: L2-normalised EfficientNet cells 4e-6, XFeat descriptors 5e-6, scores 4e-6), so
the bounds below sit ~100x above what was measured and far below what changes a decision; the decisions
themselves (top-1 place, the reference with most inliers) must be identical. The real networks use the
user's cache (exported once per machine, checked against PyTorch once per file, runtime and network code);
the runtime layer's own tests use a private one.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import cv2
import numpy as np
import pytest
import torch
from datapaths import GARDENS
from scipy.spatial import cKDTree

from vprdb.images import decode_image, to_working
from vprdb.models import get_encoder, get_extractor, get_matcher, runtime
from vprdb.models.extractors import image_to_tensor, to_features
from vprdb.models.runtime import CompiledNetwork

FRAMES = (20, 70, 120, 170)
CELL_TOLERANCE = 1e-4  # L2-normalised feature cells and VLAD entries
DESCRIPTOR_TOLERANCE = 1e-3  # L2-normalised 64-D XFeat descriptors
SCORE_TOLERANCE = 1e-4  # XFeat scores (heatmap x reliability, at most ~0.1)


def texture(seed: int) -> np.ndarray:
    """A 640x480 image of random filled shapes: plenty of corners for XFeat, stand-in for a street."""
    rng = np.random.default_rng(seed)
    img = np.full((480, 640, 3), 127, np.uint8)
    for _ in range(300):
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = (int(v) for v in rng.integers(0, [640, 480]))
        cv2.circle(img, (x, y), int(rng.integers(3, 30)), color, -1)
    return img


def frames(traverse: str) -> list[np.ndarray]:
    """GardensPoint frames at working size when present, else textures (the query ones shifted by 12 px)."""
    if GARDENS.is_dir():
        paths = [GARDENS / traverse / f"Image{i:03d}.jpg" for i in FRAMES]
        return [to_working(decode_image(path.read_bytes(), path.name)) for path in paths]
    shift = 12 if traverse == "query" else 0
    return [np.roll(texture(i), shift, axis=1) for i in FRAMES]


def accelerated(net: CompiledNetwork) -> None:
    if net.runtime == "torch":
        pytest.skip("neither openvino nor onnxruntime (with onnx) is installed")


@pytest.fixture(scope="module")
def images() -> tuple[list[np.ndarray], list[np.ndarray]]:
    return frames("day_right"), frames("query")


def test_vlad_descriptors_and_top1_places_equal_pytorch(images) -> None:
    fast, slow = get_encoder("effnet-lite0-vlad"), get_encoder("effnet-lite0-vlad", runtime="torch")
    accelerated(fast.compiled)
    refs, queries = (np.stack(batch) for batch in images)
    pairs = (("fast", fast), ("slow", slow))
    cells = {name: (enc.features(refs), enc.features(queries)) for name, enc in pairs}
    for got, want in zip(cells["fast"], cells["slow"], strict=True):
        assert np.abs(got - want).max() < CELL_TOLERANCE
    centroids = slow.fit_vocabulary(cells["slow"][0].transpose(0, 2, 3, 1).reshape(-1, slow.feature_dim))
    fast.set_vocabulary(centroids)
    top1 = {}
    for name, enc in (("fast", fast), ("slow", slow)):
        ref_vlad, query_vlad = (np.stack([d.vlad for d in enc.describe(c)]) for c in cells[name])
        top1[name] = (query_vlad @ ref_vlad.T).argmax(1)
        top1[name + "-vlad"] = ref_vlad
    assert np.abs(top1["fast-vlad"] - top1["slow-vlad"]).max() < CELL_TOLERANCE
    assert np.array_equal(top1["fast"], top1["slow"])


def test_xfeat_torch_path_equals_kornia_detect_and_compute(images) -> None:
    """The threshold-first keypoint selection reproduces kornia's exactly on the same backbone maps."""
    ext = get_extractor("xfeat", runtime="torch")
    image = images[0][0]
    with torch.inference_mode():
        out = ext.model.detectAndCompute(image_to_tensor(image), top_k=ext.max_keypoints)[0]
    want = to_features(out["keypoints"], out["descriptors"], out["scores"])
    got = ext.extract(image)
    assert np.array_equal(got.keypoints, want.keypoints)
    assert np.array_equal(got.descriptors, want.descriptors)
    assert np.array_equal(got.scores, want.scores)


def test_xfeat_keypoints_descriptors_and_matching_equal_pytorch(images) -> None:
    fast, slow = get_extractor("xfeat"), get_extractor("xfeat", runtime="torch")
    accelerated(fast.backbone)
    refs, queries = images
    best = {}
    for name, ext in (("fast", fast), ("slow", slow)):
        feats = [ext.extract(image) for image in (queries[1], *refs)]
        best[name] = [get_matcher("mnn-ransac").match(feats[0], r).num_inliers for r in feats[1:]]
        best[name + "-features"] = feats
    for got, want in zip(best["fast-features"], best["slow-features"], strict=True):
        dist, index = cKDTree(got.keypoints).query(want.keypoints)
        near = dist < 0.5
        assert near.mean() >= 0.99
        assert np.abs(got.descriptors[index[near]] - want.descriptors[near]).max() < DESCRIPTOR_TOLERANCE
        assert np.abs(got.scores[index[near]] - want.scores[near]).max() < SCORE_TOLERANCE
    assert np.argmax(best["fast"]) == np.argmax(best["slow"])


class Tiny(torch.nn.Module):
    """A one-convolution network whose weights file is the cache key's input."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 4, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.conv(x))


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    monkeypatch.setenv("VPRDB_CACHE", str(tmp_path / "cache"))
    torch.manual_seed(0)
    module = Tiny().eval()
    weights = tmp_path / "tiny.pt"
    torch.save(module.state_dict(), weights)
    exports = []
    real = runtime.export_onnx
    monkeypatch.setattr(runtime, "export_onnx", lambda *args: (exports.append(args[2]), real(*args)))
    return module, weights, exports


def test_the_cache_is_reused_and_a_corrupt_file_rebuilt(tiny) -> None:
    module, weights, exports = tiny
    x = torch.rand(1, 3, 16, 24)
    want = module(x).detach().numpy()
    first = CompiledNetwork(module, "tiny", weights)
    accelerated(first)
    assert np.abs(first(x)[0].numpy() - want).max() < 1e-5
    assert len(exports) == 1 and exports[0].is_file()
    second = CompiledNetwork(module, "tiny", weights)
    assert np.abs(second(x)[0].numpy() - want).max() < 1e-5
    assert len(exports) == 1 and second.runtime == first.runtime  # read from the cache, not exported
    exports[0].write_bytes(b"\x08\x07 truncated")
    third = CompiledNetwork(module, "tiny", weights)
    assert np.abs(third(x)[0].numpy() - want).max() < 1e-5
    assert len(exports) == 2 and third.runtime == first.runtime
    assert not [p for p in exports[0].parent.iterdir() if p.suffix == ".tmp"]


def counting_eager(monkeypatch) -> list[tuple[int, ...]]:
    """The input shape of every eager forward pass a CompiledNetwork makes (its check's among them)."""
    calls: list[tuple[int, ...]] = []
    real = CompiledNetwork._eager
    monkeypatch.setattr(
        CompiledNetwork, "_eager", lambda self, x: (calls.append(tuple(x.shape)), real(self, x))[1]
    )
    return calls


def test_a_passed_check_is_remembered_until_the_file_runtime_or_code_change(tiny, monkeypatch) -> None:
    module, weights, exports = tiny
    calls = counting_eager(monkeypatch)
    x = torch.rand(1, 3, 16, 24)
    first = CompiledNetwork(module, "tiny", weights)
    accelerated(first)
    first(x)
    assert len(calls) == 1  # checked once against PyTorch
    CompiledNetwork(module, "tiny", weights)(x)
    assert len(calls) == 1  # the same file, runtime and code: the check is not repeated
    monkeypatch.setattr(runtime, "runtime_version", lambda name: "another")
    CompiledNetwork(module, "tiny", weights)(x)
    assert len(calls) == 2  # a new runtime version checks again
    monkeypatch.setattr(runtime, "code_fingerprint", lambda module: "changed layers")
    CompiledNetwork(module, "tiny", weights)(x)
    assert len(calls) == 3  # so does changed network code
    assert len(exports) == 1


def test_a_cached_file_of_another_network_is_caught_though_a_check_was_remembered(tiny, monkeypatch) -> None:
    module, weights, exports = tiny
    x = torch.rand(1, 3, 16, 24)
    accelerated(CompiledNetwork(module, "tiny", weights))
    CompiledNetwork(module, "tiny", weights)(x)
    other = Tiny().eval()
    with torch.no_grad():
        other.conv.weight.mul_(-1.0)
    runtime.export_onnx(other, x, exports[0])  # the cache now holds a network that answers differently
    calls = counting_eager(monkeypatch)
    net = CompiledNetwork(module, "tiny", weights)
    assert np.abs(net(x)[0].numpy() - module(x).detach().numpy()).max() < 1e-5
    # checked (the file is not the one that passed), found wrong, exported again: the export is the file
    # that passed before, so its remembered check holds
    assert len(calls) == 1 and net.runtime != "torch" and len(exports) == 3


EXPORT_ONE = """
import sys, torch
from vprdb.models.runtime import export_onnx
torch.manual_seed(0)
export_onnx(torch.nn.Conv2d(3, 4, 3), torch.rand(1, 3, 64, 64), __import__("pathlib").Path(sys.argv[1]))
"""


def test_processes_exporting_at_once_leave_one_readable_file(tmp_path) -> None:
    onnx = pytest.importorskip("onnx")
    path = tmp_path / "shared.onnx"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    children = [subprocess.Popen([sys.executable, "-c", EXPORT_ONE, str(path)], env=env) for _ in range(3)]
    assert [child.wait(timeout=120) for child in children] == [0, 0, 0]
    onnx.checker.check_model(onnx.load(str(path)))
    assert [p.name for p in tmp_path.iterdir()] == ["shared.onnx"]


@pytest.mark.parametrize("wanted", ["auto", "openvino", "onnxruntime"])
def test_without_the_runtime_packages_it_runs_pytorch_with_one_warning(tiny, monkeypatch, wanted) -> None:
    module, weights, exports = tiny
    for name in ("openvino", "onnxruntime"):
        monkeypatch.setitem(sys.modules, name, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        net = CompiledNetwork(module, "tiny", weights, wanted)
        x = torch.rand(1, 3, 16, 24)
        assert torch.equal(net(x)[0], module(x))
        net(x)
    assert net.runtime == "torch" and not exports
    assert len([w for w in caught if issubclass(w.category, RuntimeWarning)]) == 1


def test_a_failed_export_runs_pytorch_with_one_warning(tiny, monkeypatch) -> None:
    module, weights, _ = tiny

    def fail(*args: object) -> None:
        raise RuntimeError("unsupported operator")

    monkeypatch.setattr(runtime, "export_onnx", fail)
    net = CompiledNetwork(module, "tiny", weights)
    accelerated(net)
    x = torch.rand(1, 3, 16, 24)
    with pytest.warns(RuntimeWarning, match="unsupported operator") as caught:
        assert torch.equal(net(x)[0], module(x))
        net(x)
    assert net.runtime == "torch" and len(caught) == 1


def test_an_encoder_without_runtime_packages_still_encodes(monkeypatch, images) -> None:
    for name in ("openvino", "onnxruntime"):
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.warns(RuntimeWarning, match="not installed"):
        enc = get_encoder("effnet-lite0-vlad")
    cells = enc.features(np.stack(images[0][:1]))
    assert enc.compiled.runtime == "torch" and cells.shape == (1, enc.feature_dim, 30, 40)


def test_an_unknown_runtime_is_a_user_error() -> None:
    from vprdb.errors import VprdbError

    with pytest.raises(VprdbError, match="unknown runtime"):
        get_extractor("xfeat", runtime="tensorrt")
