"""`vprdb compact`: the keypoints ES+PS never reads leave the map, and queries do not notice."""

from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pytest
from conftest import run_cli
from mapcheck import map_problems
from test_store import K, build_map

from vprdb.compaction import compact, compact_map
from vprdb.config import QuerySettings
from vprdb.errors import VprdbError
from vprdb.images import decode_image, to_working
from vprdb.pipeline import Localizer
from vprdb.store import MapStore, MapWriter

pytest_plugins = ["pgserver"]


@pytest.fixture
def copy_of(small_map, tmp_path):
    """A private copy of the 12-place street map, free to compact."""
    path = tmp_path / "street.vprdb"
    shutil.copy(small_map, path)
    return path


def digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def query_image(small_map, index: int) -> np.ndarray:
    path = small_map.parent / "query" / f"frame_{index:04d}.jpg"
    return to_working(decode_image(path.read_bytes(), path.name))


def kept_keypoints(path, mode: str = "es+ps", top_x: int | None = None) -> dict:
    """What a query in `mode` reads of every place."""
    with MapStore.open(path, readonly=True) as store:
        view = store.utility_view()
        kept = view.kept_masks(mode, top_x)
        ids = [int(p) for p in view.place_ids]
        return store.keypoints(ids, {p: kept[view.row[p]] for p in ids})


def all_keypoints(path) -> dict:
    with MapStore.open(path, readonly=True) as store:
        return store.keypoints([int(p) for p in store.keypoint_counts()[0]])


def assert_same_keypoints(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for p in a:
        (fa, ca), (fb, cb) = a[p], b[p]
        np.testing.assert_array_equal(ca, cb)
        for name in ("keypoints", "descriptors", "scores"):
            np.testing.assert_array_equal(getattr(fa, name), getattr(fb, name))


@pytest.mark.parametrize(("mode", "top_x"), [("es+ps", None), ("ps", 4)])
def test_compacting_keeps_exactly_the_keypoints_of_the_kept_clusters(copy_of, mode, top_x):
    expected = kept_keypoints(copy_of, mode, top_x)
    report = compact_map(copy_of, mode, top_x, batch_size=5)
    assert_same_keypoints(all_keypoints(copy_of), expected)
    assert report.keypoints_after == sum(len(f) for f, _ in expected.values()) < report.keypoints_before
    assert report.places == 12 and 0 < report.places_changed <= 12
    assert map_problems(str(copy_of)) == []  # per-cluster and per-place counts agree with the rows
    with MapStore.open(copy_of, readonly=True) as store:
        assert all(store.place(p).num_keypoints == len(expected[p][0]) for p in expected)


def strongest(kept: dict, limit: int) -> dict:
    """Of each place's kept keypoints, its `limit` strongest by score (stored order on ties), in order."""
    out = {}
    for p, (f, c) in kept.items():
        keep = np.sort(np.argsort(-f.scores, kind="stable")[:limit])
        out[p] = (f.subset(keep), c[keep])
    return out


@pytest.mark.parametrize(("mode", "limit"), [("vanilla", 40), ("es+ps", 30)])
def test_a_keypoint_budget_keeps_each_places_strongest_of_the_kept_clusters(copy_of, mode, limit):
    expected = strongest(kept_keypoints(copy_of, mode), limit)
    dry = compact_map(copy_of, mode, max_keypoints=limit, dry_run=True)
    report = compact_map(copy_of, mode, max_keypoints=limit, batch_size=5)
    assert_same_keypoints(all_keypoints(copy_of), expected)
    assert report.keypoints_after == dry.keypoints_after == sum(len(f) for f, _ in expected.values())
    assert report.places_changed == dry.places_changed == 12
    assert all(len(f) <= limit for f, _ in expected.values()) and report.ratio < 0.5
    assert map_problems(str(copy_of)) == []
    with MapStore.open(copy_of, readonly=True) as store:
        assert all(store.place(p).num_keypoints == len(expected[p][0]) for p in expected)
    again = compact_map(copy_of, mode, max_keypoints=limit)
    assert again.places_changed == 0 and again.keypoints_after == report.keypoints_after
    assert_same_keypoints(all_keypoints(copy_of), expected)


def test_the_cli_compacts_to_a_keypoint_budget(copy_of):
    out = json.loads(
        run_cli("compact", str(copy_of), "--mode", "vanilla", "--max-keypoints", "64", "--json").stdout
    )
    assert out["max_keypoints"] == 64 and out["keypoints_after"] <= 64 * out["places"]
    assert out["keypoints_after"] == sum(len(f) for f, _ in all_keypoints(copy_of).values())
    proc = run_cli("compact", str(copy_of), "--max-keypoints", "0", check=False)
    assert proc.returncode == 1 and proc.stderr.count("\n") == 1
    assert "--max-keypoints must be >= 1" in proc.stderr


def test_a_compacted_map_answers_vanilla_queries_as_the_original_answers_es_ps(small_map, copy_of):
    compact_map(copy_of, "es+ps")
    with (
        MapStore.open(small_map, readonly=True) as original,
        MapStore.open(copy_of, readonly=True) as compacted,
    ):
        before = Localizer(original, QuerySettings(mode="es+ps", top_c=6))
        after = Localizer(compacted, QuerySettings(mode="vanilla", top_c=6))
        try:
            for i in (2, 7, 10):
                image = query_image(small_map, i)
                a, b = before.localize(image), after.localize(image)
                assert [(c.place_id, c.score, c.inliers, c.kept_keypoints) for c in a.candidates] == [
                    (c.place_id, c.score, c.inliers, c.kept_keypoints) for c in b.candidates
                ]
        finally:
            before.close()
            after.close()


def test_re_running_a_compaction_changes_nothing(copy_of):
    first = compact_map(copy_of, "es+ps")
    once = all_keypoints(copy_of)
    again = compact_map(copy_of, "es+ps")
    assert again.places_changed == 0
    assert again.keypoints_before == again.keypoints_after == first.keypoints_after
    assert_same_keypoints(all_keypoints(copy_of), once)


def counts_of(path) -> np.ndarray:
    with MapStore.open(path, readonly=True) as store:
        return store.keypoint_counts()[1]


@pytest.mark.parametrize(
    ("verb", "how"),
    [
        ("drop_keypoints", {"mode": "es+ps"}),
        ("keep_strongest_keypoints", {"mode": "vanilla", "max_keypoints": 40}),
    ],
)
def test_a_killed_compaction_leaves_each_place_whole_and_a_re_run_finishes_it(
    small_map, copy_of, tmp_path, monkeypatch, verb, how
):
    clean = tmp_path / "clean.vprdb"
    shutil.copy(copy_of, clean)
    compact_map(clean, **how)
    real = getattr(MapWriter, verb)
    batches = []

    def dies_in_the_second_batch(self, place_ids, *args):
        deleted = real(self, place_ids, *args)
        batches.append(len(place_ids))
        if len(batches) == 2:
            raise KeyboardInterrupt  # the rows are gone, the transaction has not committed
        return deleted

    monkeypatch.setattr(MapWriter, verb, dies_in_the_second_batch)
    with pytest.raises(KeyboardInterrupt):
        compact_map(copy_of, batch_size=3, **how)
    monkeypatch.undo()
    assert map_problems(str(copy_of)) == []
    original, done, killed = counts_of(small_map), counts_of(clean), counts_of(copy_of)
    compacted = np.all(killed == done, axis=1)
    untouched = np.all(killed == original, axis=1)
    assert (compacted | untouched).all()
    assert (compacted & ~untouched).sum() == 3  # the first batch committed, the second rolled back
    compact_map(copy_of, **how)
    assert_same_keypoints(all_keypoints(copy_of), all_keypoints(clean))


def test_a_dry_run_reports_the_same_numbers_and_writes_nothing(copy_of):
    before = digest(copy_of)
    dry = json.loads(run_cli("compact", str(copy_of), "--dry-run", "--json").stdout)
    assert digest(copy_of) == before
    real = compact_map(copy_of, "es+ps").as_dict()
    for key in ("places", "places_changed", "keypoints_before", "keypoints_after", "ratio"):
        assert dry[key] == real[key]
    assert dry["dry_run"] and dry["file_bytes_after"] is None
    assert dry["keypoint_bytes_per_place_after"] < dry["keypoint_bytes_per_place_before"]


def test_compact_refuses_a_missing_a_foreign_or_a_read_only_map(copy_of, tmp_path):
    proc = run_cli("compact", str(tmp_path / "nowhere.vprdb"), check=False)
    assert proc.returncode == 1
    assert proc.stderr.count("\n") == 1 and "nowhere.vprdb does not exist" in proc.stderr
    junk = tmp_path / "notes.vprdb"
    junk.write_text("not a map")
    with pytest.raises(VprdbError, match="notes.vprdb is not a vprdb map"):
        compact_map(junk)
    with MapStore.open(copy_of, readonly=True) as store, pytest.raises(VprdbError, match="read-only"):
        compact(store)
    with pytest.raises(VprdbError, match="vanilla keeps every keypoint"):
        compact_map(copy_of, "vanilla")
    with pytest.raises(VprdbError, match="compact with --mode es;"):
        compact_map(copy_of, "es+ps-soft")  # a soft mode reads what its cut keeps
    with pytest.raises(VprdbError, match="0 would delete every keypoint"):
        compact_map(copy_of, top_x=0)
    with pytest.raises(VprdbError, match="0 would delete every keypoint"):
        compact_map(copy_of, "vanilla", max_keypoints=0)


@pytest.fixture(params=["duckdb", "postgresql"])
def target(request, tmp_path):
    if request.param == "duckdb":
        return str(tmp_path / "city.vprdb")
    return request.getfixturevalue("pg_database")


def test_dropped_keypoint_groups_leave_the_map_and_the_counts_follow(target):
    store, ids, records = build_map(target, n=4)
    dropped = np.zeros((len(ids), K), bool)
    dropped[:, ::2] = True  # the even clusters of every place (cluster 3 owns no keypoint row)
    dropped[1] = False  # one place keeps everything
    with store, store.writer() as w:
        gone = w.drop_keypoints(np.array(ids), dropped)
    with MapStore.open(target) as store:
        with store.writer() as w:
            assert w.drop_keypoints(np.array(ids), dropped) == 0  # a second time: nothing left to drop
        _, counts = store.keypoint_counts()
        read = store.keypoints(ids)
        for i, (pid, rec) in enumerate(zip(ids, records, strict=True)):
            keep = ~dropped[i][rec.keypoint_clusters]
            np.testing.assert_array_equal(counts[i], np.bincount(rec.keypoint_clusters[keep], minlength=K))
            assert store.place(pid).num_keypoints == keep.sum() == len(read[pid][0])
            assert set(read[pid][1].tolist()) == set(rec.keypoint_clusters[keep].tolist())
    assert gone == sum(int(dropped[i][r.keypoint_clusters].sum()) for i, r in enumerate(records))


def test_a_keypoint_budget_rewrites_the_rows_and_the_counts_follow(target):
    store, ids, records = build_map(target, n=4)
    kept = np.ones((len(ids), K), bool)
    kept[:, 0] = False  # cluster 0 goes whatever its scores
    with store, store.writer() as w:
        gone = w.keep_strongest_keypoints(np.array(ids), kept, 5)
    with MapStore.open(target) as store:
        with store.writer() as w:
            assert w.keep_strongest_keypoints(np.array(ids), kept, 5) == 0  # already within the budget
        _, counts = store.keypoint_counts()
        read = store.keypoints(ids)
        total = 0
        for i, (pid, rec) in enumerate(zip(ids, records, strict=True)):
            scores = rec.features.scores.astype(np.float16).astype(np.float32)  # stored in float16
            order = np.argsort(rec.keypoint_clusters, kind="stable")  # stored grouped by cluster
            candidates = order[kept[i][rec.keypoint_clusters[order]]]
            want = candidates[np.argsort(-scores[candidates], kind="stable")[:5]]
            total += len(rec.features) - len(want)
            f, c = read[pid]
            assert store.place(pid).num_keypoints == len(want) == len(f)
            np.testing.assert_array_equal(counts[i], np.bincount(rec.keypoint_clusters[want], minlength=K))
            np.testing.assert_array_equal(np.sort(f.scores), np.sort(scores[want]))
            assert 0 not in c.tolist()
    assert gone == total
