"""The overlays that explain a map paint what they claim, where they claim (pure image functions)."""

from __future__ import annotations

import numpy as np
import pytest

from vprdb import overlays

H, W = 48, 64  # an image of 12 x 16 cells of 4 x 4 pixels
K = 4


@pytest.fixture
def image() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (H, W, 3), dtype=np.uint8)


@pytest.fixture
def assignment() -> np.ndarray:
    """Four vertical bands of cells: cluster 0 left ... cluster 3 right."""
    return np.repeat(np.repeat(np.arange(K, dtype=np.int16)[None], 4, axis=1), 12, axis=0)


def band(cluster: int) -> tuple[slice, slice]:
    return slice(None), slice(cluster * W // K, (cluster + 1) * W // K)


def test_es_mask_paints_exactly_the_low_es_clusters_red(image, assignment):
    es_high = np.array([True, False, True, False])
    out = overlays.es_mask(image, assignment, es_high)
    assert out.shape == image.shape and out.dtype == np.uint8
    red_tinted = (out[..., 0].astype(int) > out[..., 1]) & (out[..., 0].astype(int) > out[..., 2])
    grey = (out[..., 0] == out[..., 1]) & (out[..., 1] == out[..., 2])
    for c in range(K):
        if es_high[c]:
            assert grey[band(c)].all(), f"kept cluster {c} is not grey"
        else:
            assert red_tinted[band(c)].all(), f"low-ES cluster {c} is not painted red"
            assert not grey[band(c)].any()


def test_es_mask_leaves_every_cell_grey_when_no_cluster_is_low(image, assignment):
    out = overlays.es_mask(image, assignment, np.ones(K, bool))
    assert (out[..., 0] == out[..., 1]).all() and (out[..., 1] == out[..., 2]).all()


def test_ps_map_colours_the_most_useful_cluster_blue_and_the_least_red(assignment):
    flat = np.full((H, W, 3), 128, np.uint8)
    ranking = np.array([2, 0, 3, 1])  # cluster 2 most useful, cluster 1 least
    out = overlays.ps_map(flat, assignment, ranking, alpha=1.0).astype(int)
    best, worst = out[band(2)], out[band(1)]
    assert (best[..., 2] > best[..., 0] + 50).all(), "the most useful cluster is not blue"
    assert (worst[..., 0] > worst[..., 2] + 50).all(), "the least useful cluster is not red"
    for c in range(K):
        assert (out[band(c)] == out[band(c)][0, 0]).all(), "a cluster's cells differ in colour"


def test_cluster_ranks_invert_a_ranking():
    assert overlays.cluster_ranks(np.array([2, 0, 3, 1])).tolist() == [1, 3, 0, 2]


def test_cluster_map_gives_each_cluster_its_own_colour(image, assignment):
    assert len({tuple(c) for c in overlays.cluster_palette(16)}) == 16
    palette = overlays.cluster_palette(K)
    out = overlays.cluster_map(np.zeros_like(image), assignment, K, alpha=1.0)
    for c in range(K):
        assert (out[band(c)] == palette[c]).all()


def test_keypoints_are_drawn_green_when_kept_and_red_when_discarded():
    canvas = np.zeros((H, W, 3), np.uint8)
    keypoints = np.array([[10, 10], [40, 30], [55, 8]], np.float32)
    kept = np.array([True, False, True])
    out = overlays.draw_keypoints(canvas, keypoints, kept, radius=2)
    for (x, y), k in zip(keypoints.astype(int), kept, strict=True):
        assert tuple(out[y, x]) == (overlays.GREEN if k else overlays.RED)
    assert (out[0, W - 1] == 0).all() and (canvas == 0).all(), "drew outside the dots or into the input"


def test_match_lines_join_inlier_pairs_across_the_two_images():
    query = np.zeros((H, W, 3), np.uint8)
    reference = np.zeros((H, W, 3), np.uint8)
    q = np.array([[10, 20], [30, 40]], np.float32)
    r = np.array([[10, 20], [50, 5]], np.float32)
    matches = np.array([[0, 0], [1, 1]])
    out = overlays.match_lines(query, reference, q, r, matches, np.array([True, False]), gap=8)
    assert out.shape == (H, 2 * W + 8, 3)
    in_gap = out[20, W : W + 8].astype(int)  # the inlier's horizontal line crosses the white gap
    assert ((in_gap[:, 1] > in_gap[:, 0] + 100) & (in_gap[:, 1] > in_gap[:, 2] + 100)).all()

    def reddish(img: np.ndarray) -> np.ndarray:
        img = img.astype(int)
        return (img[..., 0] > img[..., 1] + 100) & (img[..., 0] > img[..., 2] + 100)

    assert not reddish(out).any(), "outliers drawn though not asked for"
    with_outliers = overlays.match_lines(
        query, reference, q, r, matches, np.array([True, False]), draw_outliers=True, gap=8
    )
    assert reddish(with_outliers[20:40, 30 : W + 8 + 50]).any(), "the outlier's line is missing"


def test_side_by_side_pads_the_shorter_image_white():
    out = overlays.side_by_side(np.zeros((10, 5, 3), np.uint8), np.zeros((20, 7, 3), np.uint8), gap=3)
    assert out.shape == (20, 15, 3)
    assert (out[15, 2] == 255).all() and (out[15, 10] == 0).all() and (out[5, 6] == 255).all()


def test_es_chart_draws_low_bin_bars_red_and_high_bin_bars_blue():
    es = np.array([1.00, 1.01, 1.10, 1.12])  # nearly flat, as ES values are
    high = np.array([False, False, True, True])
    chart = overlays.es_chart(es, high, size=(400, 200))
    assert chart.shape == (200, 400, 3)
    slot = (400 - 64 - 12) / 4
    for c in range(4):
        x = int(64 + (c + 0.5) * slot)
        column = chart[40:170, x]
        colour = overlays.BLUE if high[c] else overlays.RED
        assert (column == colour).all(-1).any(), f"cluster {c}'s bar is not {colour}"
    heights = [int((chart[:174, int(64 + (c + 0.5) * slot)] != 255).any(-1).sum()) for c in range(4)]
    assert heights[0] < heights[1] < heights[2] < heights[3], "bars do not follow the values"


def test_colour_scale_runs_from_blue_to_red():
    low, high = overlays.colour_scale(np.array([0.0, 1.0])).astype(int)
    assert low[2] > low[0] and high[0] > high[2]


def test_overlays_refuse_a_non_rgb_image(assignment):
    with pytest.raises(ValueError, match="RGB uint8"):
        overlays.es_mask(np.zeros((H, W), np.uint8), assignment, np.ones(K, bool))
