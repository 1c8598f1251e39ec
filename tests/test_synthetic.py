"""The synthetic street: deterministic, a query traverse that looks different yet shows the same places,
repeated distractors, look-alike fronts and repeating paving, passers-by, and a demo folder that a CSV
reader can read back."""

from __future__ import annotations

import csv
import dataclasses

import cv2
import numpy as np
import pytest

from vprdb.errors import VprdbError
from vprdb.synthetic import (
    DUSK,
    QUERY,
    REFERENCE,
    Street,
    StreetConfig,
    TraverseStyle,
    demo_street,
    insert_landmark,
    landmark_patch,
    render_traverse,
    write_demo,
)
from vprdb.synthetic.objects import draw_passers_by
from vprdb.synthetic.textures import facade_segment

CONFIG = StreetConfig(seed=5, num_frames=40)


@pytest.fixture(scope="module")
def street() -> Street:
    return Street(CONFIG)


@pytest.fixture(scope="module")
def hard_street() -> Street:
    """The demo's kind of street: look-alike fronts, paving every 6 m (frames every 1.5 m)."""
    return Street(demo_street(5, 12))


def _sift_inliers(a: np.ndarray, b: np.ndarray) -> int:
    """RANSAC-homography (3 px) inliers of ratio-tested SIFT matches between two RGB images."""
    sift = cv2.SIFT_create(2000)
    (ka, da), (kb, db) = (sift.detectAndCompute(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY), None) for x in (a, b))
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = [m for m, n in pairs if m.distance < 0.8 * n.distance]
    if len(good) < 4:
        return 0
    src = np.float32([ka[m.queryIdx].pt for m in good])
    dst = np.float32([kb[m.trainIdx].pt for m in good])
    _, mask = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
    return 0 if mask is None else int(mask.sum())


def test_same_seed_renders_the_same_bytes_and_another_seed_another_street(street):
    again = Street(StreetConfig(seed=5, num_frames=40))
    for i, style in ((0, REFERENCE), (17, QUERY), (30, QUERY)):
        first = street.render(i, style)
        assert first.shape == (480, 640, 3) and first.dtype == np.uint8
        assert np.array_equal(first, again.render(i, style))
    other = Street(StreetConfig(seed=6, num_frames=40)).render(17, REFERENCE)
    assert np.abs(other.astype(int) - street.render(17, REFERENCE)).mean() > 20


def test_the_demo_street_at_dusk_renders_the_same_bytes_every_time(hard_street):
    again = Street(demo_street(5, 12))
    for i, style in ((0, REFERENCE), (4, DUSK), (11, DUSK)):
        assert np.array_equal(hard_street.render(i, style), again.render(i, style))
    assert not np.array_equal(hard_street.render(4, DUSK), Street(demo_street(6, 12)).render(4, DUSK))


def test_look_alike_fronts_share_walls_and_windows_but_not_their_shop_fronts():
    ppm, h = 40, 560
    upper, shop = slice(0, h - 5 * ppm), slice(h - 3 * ppm, h)

    def same(a: np.ndarray, b: np.ndarray, rows: slice) -> float:
        return float(np.all(a[rows] == b[rows], axis=-1).mean())

    front = facade_segment(0, 0, 3, 400, h, ppm, design=2)
    twin = facade_segment(0, 1, 9, 400, h, ppm, design=2)
    other = facade_segment(0, 1, 9, 400, h, ppm, design=1)
    assert same(front, twin, upper) > 0.9 and same(front, twin, shop) < 0.5
    assert same(front, other, upper) < 0.1
    own = facade_segment(0, 0, 3, 400, h, ppm)  # no design: as before, every front its own
    assert same(front, own, upper) < 0.1


def test_the_paving_repeats_every_period_so_every_place_shows_the_same_road(hard_street):
    road = {i: hard_street.render(i, REFERENCE)[400:].astype(int) for i in (3, 4, 7, 11)}
    assert np.abs(road[3] - road[7]).mean() < 0.5 and np.abs(road[3] - road[11]).mean() < 0.5
    assert np.abs(road[3] - road[4]).mean() > 5  # another phase of the period
    plain = Street(StreetConfig(seed=5, num_frames=12)).render(3, REFERENCE)[400:]
    assert road[3].std() > 2 * plain.std()  # setts and joints, not a smooth gradient


def test_passers_by_are_new_in_every_frame_and_cover_part_of_it(hard_street):
    street = hard_street
    calm, busy = (TraverseStyle(lateral_shift_m=1.0, seed=1, passers_by=n) for n in (0.0, 5.0))
    covered = []
    for i in range(8):
        changed = np.abs(street.render(i, busy).astype(int) - street.render(i, calm)).max(-1) > 0
        covered.append(changed.mean())
    assert max(covered) > 0.02 and min(covered) < max(covered) / 2, covered  # busy moments and quiet ones
    image = street.render(0, calm)
    rng = np.random.default_rng(0)
    assert np.array_equal(draw_passers_by(image, rng, 0, 457.0, (0.0, 1.6), (4.3, 5.7)), image)


def test_the_demo_query_is_darker_shaken_and_from_another_lane(hard_street):
    street = hard_street
    frames = range(6)
    assert np.mean([street.render(i, DUSK) for i in frames]) < 0.6 * np.mean(street.render(2, REFERENCE))
    assert street.position(2, DUSK)[1] == DUSK.lateral_shift_m > 0

    def sharpness(style: TraverseStyle) -> np.ndarray:
        grey = [cv2.cvtColor(street.render(i, style), cv2.COLOR_RGB2GRAY) for i in frames]
        return np.array([cv2.Laplacian(g, cv2.CV_64F).var() for g in grey])

    steady = sharpness(dataclasses.replace(DUSK, motion_blur_px=0, noise=0.0))
    shaken = sharpness(dataclasses.replace(DUSK, noise=0.0)) / steady
    assert shaken.max() <= 1.0 and shaken.min() < 0.7 and np.ptp(shaken) > 0.2, shaken  # more in some frames


def test_distractors_are_the_same_object_wherever_they_stand(street):
    # Kerb objects cycle car, lamp, tree, sign every 6 m: 24 m (16 frames) on, each stands where one stood.
    def same_red_paint(i: int, j: int) -> int:
        a, b = street.render(i, REFERENCE).astype(int), street.render(j, REFERENCE)
        red = (a[..., 0] - a[..., 1] > 80) & (a[..., 0] - a[..., 2] > 80)
        return int((red & np.all(a == b, axis=-1)).sum())

    assert same_red_paint(4, 20) > 300  # the red car, pixel for pixel
    assert same_red_paint(4, 12) < 50  # 12 m on, a tree stands there instead
    a, b = street.render(4, REFERENCE), street.render(20, REFERENCE)
    assert np.abs(a.astype(int) - b).mean() > 15  # while the buildings behind differ


def test_a_lateral_shift_and_new_light_change_every_frame_but_not_the_place():
    style = TraverseStyle(lateral_shift_m=0.5, brightness=1.2, gamma=0.8, colour_cast=(1.1, 1.0, 0.9), seed=3)
    street = Street(StreetConfig(seed=1, num_frames=3))
    frames = dict(render_traverse(street, style))
    assert sorted(frames) == [0, 1, 2]
    assert street.position(2, style) == (pytest.approx(2.0 + 2 * 1.5), 0.5)
    assert np.abs(frames[1].astype(int) - street.render(1, REFERENCE)).mean() > 10


def test_a_frame_outside_the_street_is_a_one_line_error(street):
    with pytest.raises(VprdbError, match="frame 40 is outside the street"):
        street.render(40, REFERENCE)


def test_a_negative_design_count_or_paving_period_is_a_one_line_error():
    for bad in ({"facade_designs": -1}, {"paving_m": -6.0}):
        with pytest.raises(VprdbError, match="facade_designs and paving_m must be >= 0"):
            StreetConfig(**bad)


def test_a_landmark_is_pasted_at_the_same_place_and_clipped_at_the_border(street):
    patch = landmark_patch()
    assert patch.shape == (96, 96, 3) and patch.dtype == np.uint8
    assert np.array_equal(patch, landmark_patch()) and not np.array_equal(patch, landmark_patch(seed=8))
    assert patch.std() > 50  # distinctive: strong contrast everywhere
    image = street.render(0, REFERENCE)
    before = image.copy()
    out = insert_landmark(image, patch, (100, 50))
    assert np.array_equal(image, before)
    assert np.array_equal(out[50:146, 100:196], patch)
    assert np.array_equal(out[:50], image[:50]) and np.array_equal(out[146:], image[146:])
    edge = insert_landmark(image, patch, (600, -20))
    assert np.array_equal(edge[:76, 600:], patch[20:, :40])


def test_the_demo_folder_reads_back_as_two_traverses_and_a_ground_truth(tmp_path):
    config = StreetConfig(seed=2, num_frames=5)
    paths = write_demo(tmp_path / "demo", config)
    assert paths.reference == tmp_path / "demo" / "reference" and paths.query == tmp_path / "demo" / "query"
    street = Street(config)
    for folder, style in ((paths.reference, REFERENCE), (paths.query, QUERY)):
        with open(folder / "positions.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        assert [r["path"] for r in rows] == [f"frame_{i:04d}.jpg" for i in range(5)]
        assert [float(r["x"]) for r in rows] == pytest.approx([2.0 + 1.5 * i for i in range(5)])
        assert {float(r["y"]) for r in rows} == {style.lateral_shift_m}
        image = cv2.imread(str(folder / rows[3]["path"]))
        assert image.shape == (480, 640, 3)
        rendered = cv2.cvtColor(street.render(3, style), cv2.COLOR_RGB2BGR)
        assert np.abs(image.astype(int) - rendered).mean() < 4 + style.noise  # JPEG q=95 of that frame
    with open(paths.ground_truth, newline="") as f:
        gt = list(csv.DictReader(f))
    assert [(r["query_image"], int(r["reference_index"])) for r in gt] == [
        (f"frame_{i:04d}.jpg", i) for i in range(5)
    ]
    assert all((paths.query / r["query_image"]).is_file() for r in gt)


def test_xfeat_finds_the_same_place_across_traverses_far_more_than_another_place(street):
    try:
        from vprdb.models import get_extractor, get_matcher

        extractor, matcher = get_extractor("xfeat"), get_matcher("mnn-ransac")
    except (ImportError, VprdbError) as exc:
        pytest.skip(f"XFeat is not available here: {exc}")
    same, other = [], []
    for i in (5, 12):
        q = extractor.extract(street.render(i, QUERY))
        r_same = extractor.extract(street.render(i, REFERENCE))
        r_other = extractor.extract(street.render(i + 24, REFERENCE))
        same.append(matcher.match(q, r_same, image_size=(640, 480)).num_inliers)
        other.append(matcher.match(q, r_other, image_size=(640, 480)).num_inliers)
    assert min(same) > 150 and min(same) > 3 * max(other), (same, other)
