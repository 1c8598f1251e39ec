"""Which map places an index ground truth calls correct: one reference traverse, or every aligned one."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from vprdb.config import MapSettings
from vprdb.errors import VprdbError
from vprdb.evaluate import Correctness, GroundTruth
from vprdb.store import MapStore, PlaceRecord
from vprdb.types import GlobalDescription, LocalFeatures

K, D = 16, 8


def _record(rng: np.random.Generator, traverse_id: int, index: int) -> PlaceRecord:
    image = rng.bytes(64)
    return PlaceRecord(
        traverse_id=traverse_id,
        seq_index=index,
        image_jpeg=image,
        original_path=f"{index:03d}.jpg",
        sha256=hashlib.sha256(image).hexdigest(),
        x=float(index),
        y=0.0,
        lat=None,
        lon=None,
        timestamp=None,
        description=GlobalDescription(
            rng.standard_normal(K * D).astype(np.float32),
            rng.standard_normal((K, D)).astype(np.float32),
            np.ones(K, bool),
            np.zeros((4, 4), np.int16),
        ),
        features=LocalFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 64), np.float32), np.zeros(0)),
        keypoint_clusters=np.zeros(0, int),
        ps_sum=np.zeros(K),
        neg_count=0,
    )


def two_traverse_map(path, lengths: dict[str, range]) -> tuple[MapStore, dict[str, list[int]]]:
    """A map whose traverses hold the given frame indices (ids per traverse, in index order)."""
    rng = np.random.default_rng(0)
    store = MapStore.create(str(path), MapSettings(num_clusters=K, position_kind="frames"))
    ids = {}
    with store.writer() as w:
        for name, indices in lengths.items():
            tid = w.ensure_traverse(name)
            ids[name] = w.add_places([_record(rng, tid, i) for i in indices])
    return store, ids


def test_traverse_all_counts_index_i_right_on_every_aligned_traverse_within_the_tolerance(tmp_path):
    store, ids = two_traverse_map(tmp_path / "m.vprdb", {"day_left": range(10), "day_right": range(10)})
    gt = GroundTruth("index", {"q.jpg": np.array(4)})
    with store:
        left_only = Correctness(store, gt, 1.0, None)  # the default: the first traverse
        right_only = Correctness(store, gt, 1.0, "day_right")
        both = Correctness(store, gt, 1.0, "all")
        order = ids["day_left"] + ids["day_right"]
        hits = {name: np.flatnonzero(j.flags(gt.target("q.jpg"), order)).tolist()
                for name, j in (("left", left_only), ("right", right_only), ("all", both))}  # fmt: skip
    assert hits["left"] == [3, 4, 5]
    assert hits["right"] == [13, 14, 15]
    assert hits["all"] == [3, 4, 5, 13, 14, 15]


def test_traverse_all_refuses_traverses_that_end_at_different_frames(tmp_path):
    store, _ = two_traverse_map(tmp_path / "m.vprdb", {"day": range(10), "dusk": range(7)})
    gt = GroundTruth("index", {"q.jpg": np.array(4)})
    with store, pytest.raises(VprdbError, match=r"aligned traverses .*day at frame 9, dusk at frame 6"):
        Correctness(store, gt, 2.0, "all")


def test_a_skipped_frame_inside_a_traverse_keeps_it_aligned(tmp_path):
    store, ids = two_traverse_map(
        tmp_path / "m.vprdb", {"day": range(10), "dusk": [i for i in range(10) if i != 4]}
    )
    gt = GroundTruth("index", {"q.jpg": np.array(5)})
    with store:
        flags = Correctness(store, gt, 0.0, "all").flags(gt.target("q.jpg"), ids["dusk"])
    assert np.flatnonzero(flags).tolist() == [4]  # dusk's fifth place holds frame 5
