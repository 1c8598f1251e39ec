"""The pipeline's pieces on a small real map: the kept-keypoint cache and the trajectory tracker."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from vprdb.config import QuerySettings
from vprdb.images import decode_image, to_working
from vprdb.pipeline import KeptKeypointCache, Localizer, TrajectoryTracker
from vprdb.sequence import AlignedFilter
from vprdb.store import MapStore


@pytest.fixture(scope="module")
def store(small_map):
    with MapStore.open(small_map, readonly=True) as s:
        yield s


def query_image(small_map, index: int) -> np.ndarray:
    path = small_map.parent / "query" / f"frame_{index:04d}.jpg"
    return to_working(decode_image(path.read_bytes(), path.name))


def test_the_keypoint_cache_serves_what_the_map_holds_and_stays_bounded(store):
    view = store.utility_view()
    kept = view.kept_masks("ps")
    ids = [int(p) for p in view.place_ids[:5]]
    cache = KeptKeypointCache(store, lambda p: kept[view.row[p]], capacity=3)
    first = cache.get(ids[:3])
    direct = store.keypoints(ids[:3], {p: kept[view.row[p]] for p in ids[:3]})
    for p in ids[:3]:
        np.testing.assert_array_equal(first[p].keypoints, direct[p][0].keypoints)
        np.testing.assert_array_equal(first[p].descriptors, direct[p][0].descriptors)
    again = cache.get(ids[2:5])
    assert again[ids[2]] is first[ids[2]]  # served from memory
    assert len(cache) == 3


def test_a_cached_stream_localizes_exactly_like_an_uncached_one(store, small_map):
    cached = Localizer(store, QuerySettings(mode="ps", top_c=5))
    uncached = Localizer(store, QuerySettings(mode="ps", top_c=5, cache_places=0))
    try:
        for i in (3, 4, 3):
            image = query_image(small_map, i)
            a, b = cached.localize(image), uncached.localize(image)
            assert [(c.place_id, c.inliers) for c in a.candidates] == [
                (c.place_id, c.inliers) for c in b.candidates
            ]
        assert len(uncached.cache) == 0
    finally:
        cached.close()
        uncached.close()


def test_the_tracker_restarts_every_n_frames_and_after_a_pause(store, small_map):
    localizer = Localizer(store, QuerySettings(mode="ps", top_c=5))
    try:
        tracker = TrajectoryTracker(localizer, reset_every=2, reset_gap_s=10)
        result = localizer.localize(query_image(small_map, 5))
        steps = [tracker.step(result, now=t) for t in (0.0, 1.0, 2.0, 30.0)]
    finally:
        localizer.close()
    assert [s["reset"] for s in steps] == [False, False, True, True]
    assert all(0 < s["mass"] <= 1 and s["trusted"] in ("sequence", "frame") for s in steps)
    assert steps[0]["answer"]["traverse"] == "reference"


@pytest.fixture(scope="module")
def two_traverse_map(small_map, tmp_path_factory):
    """The small map with six frames of a second, aligned traverse (the query route at dusk)."""
    from vprdb.pipeline import Ingestor
    from vprdb.sources import open_source

    path = tmp_path_factory.mktemp("two-traverses") / "street.vprdb"
    shutil.copyfile(small_map, path)
    with MapStore.open(path) as store:
        Ingestor(store).run(open_source(str(small_map.parent / "query"), every=2), "dusk")
    return path


def test_each_traverse_brings_its_own_c_candidates_and_the_tracker_follows_one_route(
    two_traverse_map, small_map
):
    with MapStore.open(two_traverse_map, readonly=True) as store:
        localizer = Localizer(store, QuerySettings(mode="vanilla", top_c=4))
        try:
            result = localizer.localize(query_image(small_map, 6))
            tracker = TrajectoryTracker(localizer)
            step = tracker.step(result)
        finally:
            localizer.close()
    assert len(result.candidates) == 8  # 4 per traverse, of 18 places
    assert {localizer.place_meta(c.place_id)["traverse"] for c in result.candidates} == {"reference", "dusk"}
    assert isinstance(tracker.filter, AlignedFilter)  # frame positions: the traverses are aligned
    assert step["answer"]["traverse"] in ("reference", "dusk")
