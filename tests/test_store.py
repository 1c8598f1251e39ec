"""The map store on real databases: DuckDB files, and PostgreSQL (VPRDB_TEST_PG_URL or a throwaway server)."""

from __future__ import annotations

import dataclasses
import hashlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa

from vprdb.config import MapSettings
from vprdb.errors import MapBusyError, VprdbError
from vprdb.store import MapStore, PlaceRecord
from vprdb.types import GlobalDescription, LocalFeatures

K, D, DL = 16, 8, 64
SETTINGS = MapSettings(num_clusters=K)
pytest_plugins = ["pgserver"]


@pytest.fixture(params=["duckdb", "postgresql"])
def target(request, tmp_path):
    """A place for a new map: a DuckDB file path, or a fresh PostgreSQL database (see pgserver.py)."""
    if request.param == "duckdb":
        return str(tmp_path / "city.vprdb")
    return request.getfixturevalue("pg_database")


def make_record(rng: np.random.Generator, traverse_id: int, index: int, n_kpts: int = 60) -> PlaceRecord:
    vlad = rng.standard_normal(K * D).astype(np.float32)
    presence = rng.random(K) > 0.2
    clusters = rng.integers(0, K, n_kpts)
    clusters[clusters == 3] = 4  # cluster 3 owns no keypoint: it must get no keypoint row
    image = rng.bytes(500)
    return PlaceRecord(
        traverse_id=traverse_id,
        seq_index=index,
        image_jpeg=image,
        original_path=f"frames/{index:04d}.jpg",
        sha256=hashlib.sha256(image).hexdigest(),
        x=float(index),
        y=0.5 * index,
        lat=None if index % 2 else 48.1 + index,
        lon=None if index % 2 else 11.5,
        timestamp=None if index % 3 == 0 else 1000.0 + index,
        description=GlobalDescription(
            vlad,
            rng.standard_normal((K, D)).astype(np.float32),
            presence,
            rng.integers(0, K, (30, 40)).astype(np.int16),
        ),
        features=LocalFeatures(
            rng.random((n_kpts, 2)).astype(np.float32) * 640,
            rng.standard_normal((n_kpts, DL)).astype(np.float32),
            rng.random(n_kpts).astype(np.float32),
        ),
        keypoint_clusters=clusters,
        ps_sum=rng.random(K) * presence,
        neg_count=int(rng.integers(0, 50)),
    )


def half(a: np.ndarray) -> np.ndarray:
    """What float16 storage makes of a float32 array."""
    return a.astype(np.float16).astype(np.float32)


def build_map(target: str, n: int = 6, seed: int = 0) -> tuple[MapStore, list[int], list[PlaceRecord]]:
    rng = np.random.default_rng(seed)
    store = MapStore.create(target, SETTINGS)
    with store.writer() as w:
        tid = w.ensure_traverse("day", "sunny")
        records = [make_record(rng, tid, i) for i in range(n)]
        ids = w.add_places(records)
    return store, ids, records


def test_every_stored_field_reads_back(target):
    store, ids, records = build_map(target)
    vocab = np.random.default_rng(1).standard_normal((K, D)).astype(np.float32)
    with store.writer() as w:
        assert w.vocabulary() is None
        w.set_vocabulary(vocab)
        np.testing.assert_array_equal(w.vocabulary(), vocab)
        w.set_geo_origin(48.1, 11.5)
        w.set_es(np.arange(K, dtype=np.float64) / 3, len(ids))
        w.set_model_versions({"xfeat": "0.1.4"})
    store.close()

    with MapStore.open(target, readonly=True) as ro:
        assert ro.settings == SETTINGS and ro.target == target
        np.testing.assert_array_equal(ro.vocabulary(), vocab)
        assert ro.geo_origin() == (48.1, 11.5)
        assert ro.model_versions()["xfeat"] == "0.1.4"
        es, n = ro.es_state()
        np.testing.assert_array_equal(es, np.arange(K) / 3)
        assert n == len(ids) == ro.place_count()
        [trav] = ro.traverses()
        assert (trav.name, trav.conditions, trav.place_count) == ("day", "sunny", len(ids))
        assert ro.traverse_id("day") == trav.id and ro.traverse_id("night") is None
        assert ro.known_sha256(trav.id) == {r.sha256 for r in records}

        rows = ro.utility_rows()
        np.testing.assert_array_equal(rows.place_ids, ids)
        for i, (pid, rec) in enumerate(zip(ids, records, strict=True)):
            info = ro.place(pid)
            assert (info.traverse, info.seq_index, info.original_path, info.sha256) == (
                "day",
                rec.seq_index,
                rec.original_path,
                rec.sha256,
            )
            assert (info.x, info.y, info.lat, info.lon, info.timestamp) == (
                rec.x,
                rec.y,
                rec.lat,
                rec.lon,
                rec.timestamp,
            )
            assert info.num_keypoints == len(rec.features)
            assert ro.place_image(pid) == rec.image_jpeg
            np.testing.assert_array_equal(ro.place_assignment(pid), rec.description.assignment)
            np.testing.assert_array_equal(rows.vlad[i], rec.description.vlad)
            np.testing.assert_array_equal(rows.residuals[i], rec.description.residuals)
            np.testing.assert_array_equal(rows.presence[i], rec.description.presence)
            np.testing.assert_array_equal(rows.ps_sum[i], rec.ps_sum)
            assert rows.neg_count[i] == rec.neg_count
            assert tuple(rows.positions[i]) == (rec.x, rec.y) and rows.seq_index[i] == rec.seq_index
        assert (rows.traverse_ids == trav.id).all()

        count_ids, counts = ro.keypoint_counts()
        np.testing.assert_array_equal(count_ids, ids)
        for rec, row in zip(records, counts, strict=True):
            np.testing.assert_array_equal(row, np.bincount(rec.keypoint_clusters, minlength=K))

        sizes = ro.table_bytes()
        assert sizes["keypoints"] > sum(len(r.features) * DL * 2 for r in records)
        assert sizes["places"] > sum(len(r.image_jpeg) for r in records)


def test_rows_after_an_id_are_the_newer_places(target):
    store, ids, _ = build_map(target, n=5)
    rows = store.utility_rows(after_id=ids[2])
    np.testing.assert_array_equal(rows.place_ids, ids[3:])
    assert rows.residuals.shape == (2, K, D) and rows.vlad.shape == (2, K * D)
    with store.writer() as w:
        np.testing.assert_array_equal(w.rows_after(ids[-1]).place_ids, [])
    store.close()


def test_rows_read_for_one_kind_of_slices_leave_the_other_column_out(target):
    store, ids, _ = build_map(target, n=4)
    full = store.utility_rows()
    official, raw = store.utility_rows(slice_kind="official"), store.utility_rows(slice_kind="raw")
    np.testing.assert_array_equal(official.vlad, full.vlad)
    np.testing.assert_array_equal(raw.residuals, full.residuals)
    assert official.residuals.shape == (4, K, 0) and raw.vlad.shape == (4, 0)
    for rows in (official, raw):
        np.testing.assert_array_equal(rows.ps_sum, full.ps_sum)
        np.testing.assert_array_equal(rows.presence, full.presence)
    with store.writer() as w:
        np.testing.assert_array_equal(w.rows_after(ids[1], slice_kind="official").vlad, full.vlad[2:])
    store.close()


def test_utility_rows_read_in_pieces_are_the_rows_read_at_once(target, monkeypatch):
    from vprdb.store import reads

    store, ids, _ = build_map(target, n=7)
    asked = [ids[5], ids[0], ids[3], ids[6]]  # not in id order, with gaps between them
    reads_of = {
        "all": lambda: store.utility_rows(),
        "after": lambda: store.utility_rows(after_id=ids[1], slice_kind="raw"),
        "view": lambda: store.utility_rows(slices=False),
    }
    with store.writer() as w:
        reads_of["named"] = lambda: w.rows_of(asked)
        whole = {name: read() for name, read in reads_of.items()}
        monkeypatch.setattr(reads, "CLUSTER_READ_PLACES", 3)  # pieces of 3, the last one shorter
        pieces = {name: read() for name, read in reads_of.items()}
    np.testing.assert_array_equal(whole["named"].place_ids, sorted(asked))
    for name, rows in whole.items():
        for field in dataclasses.fields(rows):
            np.testing.assert_array_equal(getattr(pieces[name], field.name), getattr(rows, field.name))
    assert whole["after"].residuals.shape == (5, K, D)
    # without slices, PostgreSQL fetches the cluster rows in binary into numpy instead of as rows
    np.testing.assert_array_equal(whole["view"].presence, whole["all"].presence)
    np.testing.assert_array_equal(whole["view"].ps_sum, whole["all"].ps_sum)
    store.close()


def test_absent_positions_read_back_as_nan(target):
    store = MapStore.create(target, SETTINGS)
    with store.writer() as w:
        rec = make_record(np.random.default_rng(0), w.ensure_traverse("day"), 0)
        rec.x = rec.y = None
        [pid] = w.add_places([rec])
    assert np.isnan(store.utility_rows().positions).all()
    assert (store.place(pid).x, store.place(pid).y) == (None, None)
    store.close()


def test_global_index_finds_each_place_first(target):
    store, ids, records = build_map(target, n=8)
    index = store.global_index()
    assert len(index) == 8
    queries = np.stack([r.description.vlad for r in records])
    found, dist = index.search(queries, top_c=3)
    np.testing.assert_array_equal(found[:, 0], ids)
    np.testing.assert_allclose(dist[:, 0], 0, atol=1e-3)
    assert (np.diff(dist, axis=1) >= 0).all()
    one, _ = index.search(queries[2], top_c=50)
    assert one.shape == (1, 8) and one[0, 0] == ids[2]
    store.close()


def test_keypoints_of_kept_clusters_only(target):
    store, ids, records = build_map(target, n=4)
    rng = np.random.default_rng(5)
    kept = {pid: rng.random(K) > 0.5 for pid in ids}
    kept[ids[1]][:] = False  # a candidate with nothing kept gets empty features
    got = store.keypoints(ids[:3], kept)
    assert set(got) == set(ids[:3])
    for pid, rec in zip(ids[:3], records[:3], strict=True):
        feats, clusters = got[pid]
        keep = kept[pid][rec.keypoint_clusters]
        order = np.argsort(rec.keypoint_clusters[keep], kind="stable")
        want = rec.features.subset(np.flatnonzero(keep)[order])
        np.testing.assert_array_equal(clusters, rec.keypoint_clusters[keep][order])
        assert set(clusters.tolist()) <= set(np.flatnonzero(kept[pid]).tolist())
        np.testing.assert_array_equal(feats.keypoints, want.keypoints)
        np.testing.assert_array_equal(feats.descriptors, half(want.descriptors))
        np.testing.assert_array_equal(feats.scores, half(want.scores))
    assert len(got[ids[1]][0]) == 0
    everything = store.keypoints([ids[3]])
    assert len(everything[ids[3]][0]) == len(records[3].features)
    store.close()


def test_keypoints_read_in_pieces_are_the_keypoints_read_at_once(target, monkeypatch):
    from vprdb.store import reads

    store, ids, _ = build_map(target, n=6)
    rng = np.random.default_rng(6)
    kept = {pid: rng.random(K) > 0.3 for pid in ids}
    asked = [ids[4], ids[0], ids[5], ids[2]]  # not in id order
    whole = store.keypoints(asked, kept)
    monkeypatch.setattr(reads, "INDEX_KEYS", 5)  # pieces that split places
    pieces = store.keypoints(asked, kept)
    assert list(pieces) == list(whole) == asked
    for pid in asked:
        (a, ca), (b, cb) = whole[pid], pieces[pid]
        assert len(a) > 0
        np.testing.assert_array_equal(ca, cb)
        for x, y in zip(
            (a.keypoints, a.descriptors, a.scores), (b.keypoints, b.descriptors, b.scores), strict=True
        ):
            np.testing.assert_array_equal(x, y)
    store.close()


def test_reads_inside_hold_share_one_connection_and_still_see_new_writes(target):
    store, ids, records = build_map(target, n=3)
    with store.hold(), store.hold():
        first = store.keypoints(ids[:2])
        with store.writer() as w:  # a writer of the same process still gets in
            w.add_places([make_record(np.random.default_rng(7), records[0].traverse_id, 9)])
        assert store.place_count() == 4
        again = store.keypoints(ids[:2])
    for pid in ids[:2]:
        np.testing.assert_array_equal(first[pid][0].descriptors, again[pid][0].descriptors)
    store.close()


WRITE_ONCE = """
import sys
from vprdb.store import MapStore
with MapStore.open(sys.argv[1]) as store, store.writer() as w:
    w.ensure_traverse("other")
"""


def test_a_hold_that_has_read_nothing_leaves_the_file_to_other_writers(tmp_path):
    """A query holds its map for each frame's reads: a frame served from memory reads nothing, and must
    not keep another process's ingest waiting (DuckDB: one writer, and no writer beside a reader)."""
    target = str(tmp_path / "city.vprdb")
    build_map(target, n=2)[0].close()
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    with MapStore.open(target, readonly=True) as ro, ro.hold():
        done = subprocess.run(
            [sys.executable, "-c", WRITE_ONCE, target], env=env, capture_output=True, text=True, timeout=120
        )
        assert done.returncode == 0, done.stderr
        assert [t.name for t in ro.traverses()] == ["day", "other"]  # the first read sees the write


@pytest.mark.parametrize(("name", "link"), [("city.vprdb", "symbolic"), ("it's a map.vprdb", "hard")])
def test_a_duckdb_file_stays_held_until_the_last_reader_of_the_process_lets_it_go(tmp_path, name, link):
    """Readers of one process share one attachment of a file, however they name it: another reader's
    connection closing while the first still reads must not release the file to a writer of another
    process."""
    target = str(tmp_path / name)
    build_map(target, n=2)[0].close()
    other = tmp_path / "link.vprdb"
    if link == "symbolic":
        other.symlink_to(target)
    else:
        os.link(target, other)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}

    def write_once() -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-c", WRITE_ONCE, target], env=env, capture_output=True, text=True, timeout=120
        )

    by_link = f"duckdb:///{other}"  # a URL keeps the link's name (a path is resolved when opened)
    with MapStore.open(target, readonly=True) as first, MapStore.open(by_link, readonly=True) as second:
        with first.hold():
            assert first.place_count() == 2  # this hold's connection is open from here on
            assert [t.name for t in second.traverses()] == ["day"]  # a connection opened and closed
            refused = write_once()
            assert refused.returncode != 0 and "in use by another writer" in refused.stderr
        done = write_once()
        assert done.returncode == 0, done.stderr
        assert [t.name for t in second.traverses()] == ["day", "other"]


def test_a_failing_writer_leaves_nothing_half_written(target):
    store, ids, records = build_map(target, n=3)
    before = store.utility_rows()
    rng = np.random.default_rng(9)
    with pytest.raises(RuntimeError, match="crash"), store.writer() as w:
        tid = w.ensure_traverse("night")
        w.add_places([make_record(rng, tid, 100 + i) for i in range(2)])
        w.add_utility(np.array(ids), np.ones((3, K)), np.ones(3, np.int64))
        w.set_es(np.ones(K), 99)
        raise RuntimeError("crash mid-batch")
    assert store.place_count() == 3 and [t.name for t in store.traverses()] == ["day"]
    after = store.utility_rows()
    np.testing.assert_array_equal(after.ps_sum, before.ps_sum)
    np.testing.assert_array_equal(after.neg_count, before.neg_count)
    assert store.es_state()[1] == 0
    # a duplicate place (same traverse, same sha256) fails its whole batch, not just itself
    with pytest.raises(VprdbError, match="stored once"), store.writer() as w:
        w.add_places([make_record(rng, records[0].traverse_id, 50), records[0]])
    assert store.place_count() == 3
    store.close()


def test_add_utility_increments_exactly(target):
    store, ids, records = build_map(target, n=5)
    rng = np.random.default_rng(3)
    touched = np.array([ids[4], ids[0], ids[2]])
    ps_delta = rng.random((3, K))
    ps_delta[1, 5] = 0.0
    neg_delta = np.array([1, 0, 2], np.int64)
    for _ in range(2):
        with store.writer() as w:
            w.add_utility(touched, ps_delta, neg_delta)
    rows = store.utility_rows()
    want_ps = np.stack([r.ps_sum for r in records])
    want_neg = np.array([r.neg_count for r in records])
    for row, pid in enumerate(touched):
        i = ids.index(int(pid))
        want_ps[i] = want_ps[i] + ps_delta[row] + ps_delta[row]
        want_neg[i] += 2 * neg_delta[row]
    np.testing.assert_array_equal(rows.ps_sum, want_ps)
    np.testing.assert_array_equal(rows.neg_count, want_neg)
    with pytest.raises(VprdbError, match="once"), store.writer() as w:
        w.add_utility(np.array([ids[0], ids[0]]), np.ones((2, K)), np.ones(2, np.int64))
    store.close()


def test_create_refuses_an_existing_map(target):
    build_map(target, n=1)[0].close()
    with pytest.raises(VprdbError, match="already"):
        MapStore.create(target, SETTINGS)


def test_a_missing_map_is_a_one_line_error(tmp_path):
    with pytest.raises(VprdbError, match=r"map .*nowhere.vprdb does not exist"):
        MapStore.open(tmp_path / "nowhere.vprdb")


def test_a_readonly_opener_cannot_write(target):
    build_map(target, n=2)[0].close()
    with MapStore.open(target, readonly=True) as ro:
        with pytest.raises(VprdbError, match="read-only"), ro.writer():
            pass
        with pytest.raises(sa.exc.DBAPIError), ro._read() as conn:  # even raw SQL cannot change the map
            conn.execute(sa.text("DELETE FROM keypoints"))
        assert len(ro.keypoints([ro.utility_rows().place_ids[0]])) == 1
    with MapStore.open(target) as rw:
        assert rw.keypoint_counts()[1].sum() == 120


HOLD_WRITER = """
import sys, time
from vprdb.store import MapStore
store = MapStore.open(sys.argv[1])
with store.writer() as w:
    w.ensure_traverse("held")
    print("holding", flush=True)
    time.sleep(60)
"""


def test_a_second_process_gets_a_busy_error_while_a_writer_holds_the_map(tmp_path):
    target = str(tmp_path / "city.vprdb")
    build_map(target, n=2)[0].close()
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_WRITER, target], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert holder.stdout.readline().strip() == "holding"
        for readonly in (True, False):
            with pytest.raises(MapBusyError) as err:
                MapStore.open(target, readonly=readonly)
            assert str(err.value) == f"map {target} is in use by another writer"
    finally:
        holder.kill()
        holder.wait()
    with MapStore.open(target, readonly=True) as ro:  # a killed writer leaves the map whole
        assert ro.place_count() == 2 and [t.name for t in ro.traverses()] == ["day"]
