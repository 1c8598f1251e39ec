"""Global encoders: VLAD maths, cluster maps, the vocabulary, EfficientNet-Lite and NetVLAD checkpoints."""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import matplotlib
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vprdb.clustering import fit_kmeans
from vprdb.errors import VprdbError
from vprdb.models import get_encoder
from vprdb.models.netvlad import NetVLADModel
from vprdb.models.vlad import aggregate, nearest_centroid
from vprdb.types import keypoint_clusters, upsample_assignment

REAL_IMAGE = Path(matplotlib.get_data_path()) / "sample_data" / "grace_hopper.jpg"


def textured_scene(seed: int, size: tuple[int, int] = (720, 540)) -> np.ndarray:
    """A deterministic RGB scene of coloured rectangles, discs and lines, (H, W, 3) uint8."""
    rng = np.random.default_rng(seed)
    width, height = size
    img = np.full((height, width, 3), rng.integers(0, 255, 3), np.uint8)
    for _ in range(120):
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        kind = rng.integers(3)
        if kind == 0:
            corner = (x + int(rng.integers(10, 90)), y + int(rng.integers(10, 90)))
            cv2.rectangle(img, (x, y), corner, colour, -1)
        elif kind == 1:
            cv2.circle(img, (x, y), int(rng.integers(5, 50)), colour, -1)
        else:
            end = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            cv2.line(img, (x, y), end, colour, int(rng.integers(1, 6)))
    return img


def real_image() -> np.ndarray:
    bgr = cv2.imread(str(REAL_IMAGE))
    return cv2.resize(bgr, (640, 480), interpolation=cv2.INTER_AREA)[:, :, ::-1].copy()


@pytest.fixture(scope="module")
def lite0():
    return get_encoder("effnet-lite0-vlad", num_clusters=16)


# --- VLAD maths -------------------------------------------------------------------------------------


def test_vlad_of_a_hand_computed_example():
    # 4 cells in 2-D, centroids e_x and e_y; cells 0, 2 go to cluster 0 and 1, 3 to cluster 1.
    cells = torch.tensor([[1.0, 0.0], [0.6, 0.8], [0.8, 0.6], [0.0, 1.0]])
    centroids = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    features = cells.T.reshape(1, 2, 2, 2)  # (B, D, h, w), cells in row-major order
    assignment = nearest_centroid(cells[None], centroids).view(1, 2, 2)
    (desc,) = aggregate(features, assignment, centroids)

    np.testing.assert_array_equal(desc.assignment, [[0, 1], [0, 1]])
    assert desc.assignment.dtype == np.int16
    np.testing.assert_allclose(desc.residuals, [[-0.2, 0.6], [0.6, -0.2]], atol=1e-6)
    # each slice has norm sqrt(0.4): intra-normalised, then both scaled by 1/sqrt(2)
    a, b = 0.2 / np.sqrt(0.4) / np.sqrt(2), 0.6 / np.sqrt(0.4) / np.sqrt(2)
    np.testing.assert_allclose(desc.vlad, [-a, b, b, -a], atol=1e-6)
    np.testing.assert_array_equal(desc.presence, [True, True])
    assert desc.vlad.dtype == np.float32 and desc.residuals.dtype == np.float32


def test_an_absent_cluster_has_a_zero_slice_and_the_vlad_stays_unit_norm():
    cells = torch.tensor([[1.0, 0.0], [0.6, 0.8], [0.8, 0.6], [0.0, 1.0]])
    centroids = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]])
    features = cells.T.reshape(1, 2, 2, 2)
    (desc,) = aggregate(features, nearest_centroid(cells[None], centroids).view(1, 2, 2), centroids)
    np.testing.assert_array_equal(desc.presence, [True, True, False])
    np.testing.assert_array_equal(desc.residuals[2], [0, 0])
    np.testing.assert_array_equal(desc.vlad[4:], [0, 0])
    assert np.linalg.norm(desc.vlad) == pytest.approx(1.0, abs=1e-6)


# --- cluster maps ----------------------------------------------------------------------------------


def test_the_cluster_map_upsamples_to_the_image_by_nearest_cell():
    assignment = np.arange(30 * 40, dtype=np.int16).reshape(30, 40)
    full = upsample_assignment(assignment, size=(640, 480))
    assert full.shape == (480, 640) and full.dtype == np.int16
    assert full[0, 0] == 0 and full[0, 15] == 0 and full[0, 16] == 1
    assert full[15, 0] == 0 and full[16, 0] == 40
    assert full[479, 639] == assignment[29, 39]


def test_keypoints_take_the_cluster_of_their_cell_and_clamp_at_the_borders():
    assignment = np.arange(30 * 40, dtype=np.int16).reshape(30, 40)
    keypoints = np.array([[639.9, 0.0], [0.0, 479.99], [640.0, 480.0], [-3.0, 700.0], [16.0, 15.9]])
    clusters = keypoint_clusters(keypoints, assignment, image_size=(640, 480))
    assert clusters.dtype == np.int16
    np.testing.assert_array_equal(clusters, [39, 29 * 40, 29 * 40 + 39, 29 * 40, 1])

    rng = np.random.default_rng(0)
    inside = rng.uniform([0, 0], [640, 480], size=(500, 2))
    full = upsample_assignment(assignment, (640, 480))
    expected = full[inside[:, 1].astype(int), inside[:, 0].astype(int)]
    np.testing.assert_array_equal(keypoint_clusters(inside, assignment, (640, 480)), expected)
    assert keypoint_clusters(np.zeros((0, 2)), assignment).shape == (0,)


# --- vocabulary ------------------------------------------------------------------------------------


def test_kmeans_finds_separated_clusters_and_is_deterministic_for_a_seed():
    rng = np.random.default_rng(1)
    centres = np.eye(4, 8, dtype=np.float32) * 5
    cells = (centres[rng.integers(4, size=4000)] + rng.normal(0, 0.1, (4000, 8))).astype(np.float32)
    fitted = fit_kmeans(cells, 4, seed=3)
    assert fitted.dtype == np.float32 and fitted.shape == (4, 8)
    np.testing.assert_allclose(fitted[np.argsort(fitted.argmax(1))], centres, atol=0.02)
    np.testing.assert_array_equal(fit_kmeans(cells, 4, seed=3), fitted)
    # the subsampled path (more cells than the cap) is seeded too
    np.testing.assert_array_equal(
        fit_kmeans(cells, 4, seed=5, max_cells=500), fit_kmeans(cells, 4, seed=5, max_cells=500)
    )
    with pytest.raises(VprdbError, match="at least 4"):
        fit_kmeans(cells[:3], 4)


# --- EfficientNet-Lite -----------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "dim"), [("effnet-lite0-vlad", 112), ("effnet-lite2-vlad", 120)])
def test_effnet_gives_a_30x40_grid_of_unit_cells_at_640x480(name, dim):
    enc = get_encoder(name)
    assert enc.feature_dim == dim and enc.needs_vocabulary and enc.vocabulary is None
    feats = enc.features(real_image()[None])
    assert feats.shape == (1, dim, 30, 40) and feats.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(feats, axis=1), 1.0, atol=1e-5)


def fit_on_other_scenes(enc) -> np.ndarray:
    """A vocabulary from scenes no test image shows (on its own cells a k-means leaves ~zero residuals)."""
    feats = enc.features(np.stack([textured_scene(100 + i)[:480, :640] for i in range(3)]))
    return enc.fit_vocabulary(feats.transpose(0, 2, 3, 1).reshape(-1, enc.feature_dim), seed=0)


def test_effnet_lite0_describes_a_real_image(lite0):
    vocabulary = fit_on_other_scenes(lite0)
    assert vocabulary.shape == (16, 112) and vocabulary.dtype == np.float32
    np.testing.assert_array_equal(fit_on_other_scenes(lite0), vocabulary)
    np.testing.assert_array_equal(lite0.vocabulary, vocabulary)

    feats = lite0.features(real_image()[None])
    desc = lite0.describe(feats)[0]
    assert desc.vlad.shape == (16 * 112,) and np.linalg.norm(desc.vlad) == pytest.approx(1.0, abs=1e-5)
    assert desc.assignment.shape == (30, 40) and desc.assignment.dtype == np.int16
    # presence, assignment and residuals agree with each other and with the features
    np.testing.assert_array_equal(desc.presence, np.isin(np.arange(16), desc.assignment))
    x = feats[0].reshape(112, -1).T
    labels = desc.assignment.ravel()
    d2 = ((x[:, None, :] - vocabulary[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(labels, d2.argmin(1))
    for k in range(16):
        expected = (x[labels == k] - vocabulary[k]).sum(0)
        np.testing.assert_allclose(desc.residuals[k], expected, atol=1e-4)
        if np.linalg.norm(expected) > 1e-3:  # an absent cluster has no direction
            slice_k = desc.vlad[k * 112 : (k + 1) * 112]
            direction = expected / np.linalg.norm(expected)
            np.testing.assert_allclose(slice_k / np.linalg.norm(slice_k), direction, atol=1e-4)
    assert lite0.encode(real_image()[None])[0].vlad == pytest.approx(desc.vlad, abs=1e-5)


def test_two_nearby_crops_of_a_scene_are_closer_than_another_scene(lite0):
    scene, other = textured_scene(10), textured_scene(11)
    images = np.stack([scene[:480, :640], scene[32:512, 48:688], other[:480, :640]])
    fit_on_other_scenes(lite0)
    a, b, c = (d.vlad for d in lite0.encode(images))
    assert np.linalg.norm(a - b) < np.linalg.norm(a - c)


def test_encoder_settings_and_vocabulary_are_checked():
    with pytest.raises(VprdbError, match="unknown settings"):
        get_encoder("effnet-lite0-vlad", clusters=16)
    enc = get_encoder("effnet-lite0-vlad", num_clusters=8)
    with pytest.raises(VprdbError, match="no vocabulary"):
        enc.describe(np.zeros((1, 112, 30, 40), np.float32))
    with pytest.raises(VprdbError, match=r"\(8, 112\)"):
        enc.set_vocabulary(np.zeros((16, 112), np.float32))
    with pytest.raises(VprdbError, match="uint8"):
        enc.features(np.zeros((1, 480, 640, 3), np.float32))


# --- NetVLAD VGG16 ---------------------------------------------------------------------------------


def save_netvlad_checkpoint(path: Path, num_clusters: int = 16, bias: bool = False) -> dict:
    """Random weights in the pytorch-NetVlad layout, wrapped as its training script saves them."""
    torch.manual_seed(0)
    state = NetVLADModel(num_clusters, bias=bias).state_dict()
    state["pool.centroids"] = F.normalize(torch.randn(num_clusters, 512), dim=1) * 0.5
    state["pool.conv.weight"] = torch.randn(num_clusters, 512, 1, 1)
    if bias:
        state["pool.conv.bias"] = torch.randn(num_clusters)
    torch.save(
        {
            "epoch": 7,
            "state_dict": state,
            "best_score": np.float64(0.81),
            "parse_args": argparse.Namespace(num_clusters=num_clusters),
        },
        path,
    )
    return state


def test_netvlad_keys_follow_torchvision_vgg16_features():
    keys = [k for k in NetVLADModel(16, bias=False).state_dict() if k.startswith("encoder.")]
    convs = sorted({int(k.split(".")[1]) for k in keys})
    assert convs == [0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28]


@pytest.mark.parametrize("bias", [False, True])
def test_netvlad_from_a_checkpoint_assigns_by_the_argmax_of_its_conv(tmp_path, bias):
    path = tmp_path / "model_best.pth.tar"
    state = save_netvlad_checkpoint(path, bias=bias)
    enc = get_encoder("netvlad-vgg16", weights=str(path), num_clusters=16)
    assert not enc.needs_vocabulary and enc.feature_dim == 512
    np.testing.assert_array_equal(enc.vocabulary, state["pool.centroids"].numpy())

    feats = enc.features(textured_scene(3)[None, :480, :640])
    assert feats.shape == (1, 512, 30, 40)
    np.testing.assert_allclose(np.linalg.norm(feats, axis=1), 1.0, atol=1e-5)
    (desc,) = enc.describe(feats)
    logits = F.conv2d(torch.from_numpy(feats), state["pool.conv.weight"], state.get("pool.conv.bias"))
    np.testing.assert_array_equal(desc.assignment, logits.argmax(1)[0].numpy())
    assert desc.vlad.shape == (16 * 512,) and np.linalg.norm(desc.vlad) == pytest.approx(1.0, abs=1e-5)
    x, c = feats[0].reshape(512, -1).T, state["pool.centroids"].numpy()
    k = int(desc.assignment[0, 0])
    np.testing.assert_allclose(desc.residuals[k], (x[desc.assignment.ravel() == k] - c[k]).sum(0), atol=1e-3)
    with pytest.raises(VprdbError, match="centroids from the checkpoint"):
        enc.fit_vocabulary(x)


def test_netvlad_soft_vlad_matches_the_official_soft_residuals(tmp_path):
    path = tmp_path / "ckpt.pth"
    state = save_netvlad_checkpoint(path, num_clusters=8)
    enc = get_encoder("netvlad-vgg16", weights=str(path), num_clusters=8, soft_vlad=True)
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(1, 512, 3, 4)).astype(np.float32)
    feats /= np.linalg.norm(feats, axis=1, keepdims=True)
    (desc,) = enc.describe(feats)
    x = feats[0].reshape(512, -1).T
    soft = torch.from_numpy(x @ state["pool.conv.weight"].flatten(1).numpy().T).softmax(-1).numpy()
    c = state["pool.centroids"].numpy()
    expected = np.stack([(soft[:, k, None] * (x - c[k])).sum(0) for k in range(8)])
    np.testing.assert_allclose(desc.residuals, expected, atol=1e-4)
    intra = expected / np.linalg.norm(expected, axis=1, keepdims=True)
    np.testing.assert_allclose(desc.vlad, intra.ravel() / np.linalg.norm(intra), atol=1e-5)
    np.testing.assert_array_equal(desc.assignment.ravel(), soft.argmax(1))


def test_a_bad_netvlad_checkpoint_is_named_in_one_line(tmp_path):
    path = tmp_path / "broken.pth"
    state = save_netvlad_checkpoint(path)
    del state["encoder.28.weight"]
    torch.save({"state_dict": state}, path)
    with pytest.raises(VprdbError, match=r"broken\.pth lacks encoder\.28\.weight"):
        get_encoder("netvlad-vgg16", weights=str(path))
    save_netvlad_checkpoint(tmp_path / "k16.pth")
    with pytest.raises(VprdbError, match="16 clusters but 64"):
        get_encoder("netvlad-vgg16", weights=str(tmp_path / "k16.pth"), num_clusters=64)
    with pytest.raises(VprdbError, match="needs a pytorch-NetVlad checkpoint"):
        get_encoder("netvlad-vgg16")
    with pytest.raises(VprdbError, match="does not exist"):
        get_encoder("netvlad-vgg16", weights=str(tmp_path / "missing.pth"))
    (tmp_path / "garbage.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(VprdbError, match=r"cannot read NetVLAD checkpoint .*garbage\.pth"):
        get_encoder("netvlad-vgg16", weights=str(tmp_path / "garbage.pth"))
