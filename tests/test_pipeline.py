"""The pipeline's pieces on a small real map: the kept-keypoint cache, the trajectory tracker, the
shortlist's size."""

from __future__ import annotations

import dataclasses
import shutil
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from vprdb.config import QuerySettings, map_settings
from vprdb.images import decode_image, to_working
from vprdb.pipeline import Ingestor, KeptKeypointCache, Localizer, TrajectoryTracker
from vprdb.pipeline.query import StepReads
from vprdb.sequence import AlignedFilter
from vprdb.sources import open_source
from vprdb.store import MapStore
from vprdb.synthetic import StreetConfig, write_demo
from vprdb.utility import TraverseCover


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


def test_step_reads_read_the_first_step_at_once_and_the_next_ones_ahead_only_when_asked():
    reader = ThreadPoolExecutor(1)
    steps = [np.array([1, 2]), np.array([3]), np.array([4, 5])]
    started = [threading.Event() for _ in steps]
    threads: list[int] = []

    def read(step: np.ndarray) -> list[int]:
        threads.append(threading.get_ident())
        started[len(threads) - 1].set()
        return step.tolist()

    try:
        lazy = StepReads(reader, read, steps, ahead=False)
        assert started[0].wait(5)  # the first step is read before anyone takes it
        assert lazy.take() == [1, 2]
        time.sleep(0.2)
        assert not started[1].is_set()  # without `ahead`, a step is read only when taken
        assert lazy.take() == [3] and lazy.take() == [4, 5]
        with pytest.raises(IndexError):
            lazy.take()
        assert set(threads) == {threads[0]} != {threading.get_ident()}  # all in the read thread

        threads.clear()
        for event in started:
            event.clear()
        eager = StepReads(reader, read, steps, ahead=True)
        # with `ahead` every step is read back to back, before any is taken
        assert all(event.wait(5) for event in started)
        assert eager.take() == [1, 2] and eager.take() == [3] and eager.take() == [4, 5]
        eager.settle()
    finally:
        reader.shutdown(wait=True)


def test_a_failed_read_is_raised_where_its_step_is_taken_and_dropped_when_not_needed():
    reader = ThreadPoolExecutor(1)
    release = threading.Event()

    def read(step: np.ndarray) -> list[int]:
        if step[0] == 2:
            release.wait(5)
            raise OSError("the disk went away")
        return step.tolist()

    try:
        reads = StepReads(reader, read, [np.array([2]), np.array([3])], ahead=True)
        with pytest.raises(OSError, match="went away"):
            release.set()
            reads.take()
        # a read left running when the frame ends is waited for and its failure dropped
        release.clear()
        slow = StepReads(reader, read, [np.array([1]), np.array([2]), np.array([3])], ahead=True)
        assert slow.take() == [1]
        threading.Timer(0.1, release.set).start()
        slow.settle()  # the failing read and the one queued behind it
        assert reader.submit(lambda: "free").result(timeout=5) == "free"  # nothing left in flight
    finally:
        reader.shutdown(wait=True)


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


def test_a_shortlist_holds_c_for_each_traverse_that_sees_its_places_not_for_every_traverse(tmp_path):
    # a traverse of the same route in another condition brings C candidates of its own; short drives
    # down other streets see none of the route's places and must not widen its shortlists
    route = write_demo(tmp_path / "route", StreetConfig(seed=4, num_frames=12))
    other = write_demo(tmp_path / "other", StreetConfig(seed=9, num_frames=8))
    elsewhere = [f for folder in (other.reference, other.query) for f in open_source(str(folder))]
    drives = {}  # four frames each, 100 frames apart from each other and from the route
    for k in range(4):
        frames = elsewhere[4 * k : 4 * k + 4]
        drives[f"drive{k}"] = [dataclasses.replace(f, index=100 * k + 100 + i) for i, f in enumerate(frames)]
    day, dusk = (list(open_source(str(folder))) for folder in (route.reference, route.query))
    image = to_working(decode_image(dusk[5].data, dusk[5].name))
    settings = map_settings(position_kind="frames", max_keypoints=256)

    def shortlist_sizes(path, stages: list[dict]) -> list[int]:
        """The size of the shortlist of one route frame after each stage of traverses is ingested."""
        sizes = []
        with MapStore.create(path, settings) as store:
            ingestor = Ingestor(store)
            for stage in stages:
                for name, frames in stage.items():
                    ingestor.run(frames, name)
                localizer = Localizer(store, QuerySettings(top_c=5))
                description, _, _ = localizer.observe(image)
                sizes.append(len(localizer.shortlist(description)[0]))
                assert len(localizer.shortlist(description, top_c=3)[0]) == 3  # asked: as asked
                localizer.close()
        return sizes

    assert shortlist_sizes(tmp_path / "route.vprdb", [{"day": day}, {"dusk": dusk}, drives]) == [5, 10, 10]
    assert shortlist_sizes(tmp_path / "drives.vprdb", [{"day": day, **drives}]) == [5]


def test_the_traverse_cover_counts_the_traverses_within_p_of_a_place():
    along = np.column_stack([np.arange(100.0), np.zeros(100)])
    positions = np.vstack([along, along, along[:30] + [0.0, 1.5], along[:10] + [5000.0, 0.0]])
    traverses = np.repeat([1, 2, 3, 4], [100, 100, 30, 10])
    cover = TraverseCover(positions, traverses, radius=2.0)
    # (29, 1.5) lies 1.8 from (30, 0) and 2.5 from (31, 0)
    assert [cover.count(r) for r in (0, 29, 30, 31, 99, 100, 200, 230)] == [3, 3, 3, 2, 2, 3, 3, 1]
    assert cover.most([31, 230]) == 2 and cover.most([]) == 1
    narrow = TraverseCover(positions, traverses, radius=1.0)  # the third traverse, 1.5 away, is beyond P
    assert [narrow.count(r) for r in (0, 200, 230)] == [2, 1, 1]
