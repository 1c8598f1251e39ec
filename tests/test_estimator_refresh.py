"""The sampled estimator's refreshes in a real map (DuckDB files, and PostgreSQL when a server is
available): what an ingest stores is what the replay in commit order gives, whatever the batches and
writers, and a map from before refresh existed upgrades, keeps its ES and passes the check."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_migrations import sql
from test_store import make_record

from vprdb import utility
from vprdb.compaction import compact_map
from vprdb.config import MapSettings
from vprdb.pipeline import MapUtilityState, SampledMapState, switch_estimator
from vprdb.reports import utility_report
from vprdb.store import MapStore, downgrade_map, migrate, upgrade_map
from vprdb.store.blobs import to_blob
from vprdb.utility import ps_values
from vprdb.utility.estimator import batch_sampled, staleness_bound

pytest_plugins = ["pgserver"]
K = 16


@pytest.fixture(params=["duckdb", "postgresql"])
def target(request, tmp_path):
    if request.param == "duckdb":
        return str(tmp_path / "grown.vprdb")
    return request.getfixturevalue("pg_database")


def sampled(refresh: int = 2) -> MapSettings:
    return MapSettings(
        num_clusters=K, utility_estimator="sampled", utility_samples=6, utility_refresh=refresh
    )


def grow(store: MapStore, state: SampledMapState, rng, sizes: list[int]) -> None:
    for size in sizes:
        start = store.place_count()
        state.commit(store, [make_record(rng, 0, start + i) for i in range(size)], ("day", ""))


def checked(target: str) -> dict:
    report = utility_report(target, recompute=True)
    assert report["max_relative_difference"] < 1e-9
    return report


def test_batches_of_any_size_store_what_the_replay_gives_within_the_bound(target):
    rng = np.random.default_rng(0)
    with MapStore.create(target, sampled()) as store:
        grow(
            store, SampledMapState.load(store), rng, [1, 3, 8, 1, 5, 8, 2]
        )  # a place refreshed in its own batch
        index = store.place_index()
    n = len(index.place_ids)
    assert n == 28
    assert index.estimated_at.min() >= staleness_bound(n, 2) > 14
    assert (index.estimated_at < n).any()  # not all re-estimated at the end: the schedule, not a sweep
    drift = checked(target)["drift"]
    assert drift["oldest_estimate"] == index.estimated_at.min()
    assert drift["refresh_bound"] == staleness_bound(n, 2)


def test_two_writers_of_one_map_follow_one_schedule(target):
    """Each writer follows the refreshes the other made (they are the map's schedule) before its own."""
    rng = np.random.default_rng(1)
    with MapStore.create(target, sampled()) as store:
        first, second = SampledMapState.load(store), SampledMapState.load(store)
        for state, size in ((first, 4), (second, 3), (second, 2), (first, 6), (second, 5)):
            grow(store, state, rng, [size])
    checked(target)


@pytest.mark.parametrize("distance", ["official", "raw"])
def test_readers_of_a_grown_map_see_each_place_estimated_against_todays_map(target, distance):
    """A stored estimate dates from the map size it was made at; the view a query reads estimates the
    places it asks for against today's map, as moving the whole map to the estimator at once would."""
    rng = np.random.default_rng(3)
    settings = dataclasses.replace(sampled(refresh=0), utility_distance=distance)
    with MapStore.create(target, settings) as store:
        grow(store, SampledMapState.load(store), rng, [4, 8, 8, 8, 8])
        rows, index = store.utility_rows(), store.place_index()
        stored, view = store.utility_view(fresh=False), store.utility_view()
    s = store.settings
    slices = utility.distance_slices(rows.vlad, rows.residuals, s.utility_distance)
    args = (rows.presence, rows.positions, s.positive_radius, s.utility_samples)
    whole = batch_sampled(index.place_ids, index.ranks, slices, *args)
    expected = np.nan_to_num(ps_values(whole.state))
    every = np.arange(len(view))
    assert len(every) == 36
    assert np.abs(np.nan_to_num(stored.ps_of(every)) - expected).max() > 1e-3  # stale as stored
    some = np.array([30, 2, 30, 17])  # asked twice, in no order: each estimated once
    np.testing.assert_allclose(np.nan_to_num(view.ps_of(some)), expected[some], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(np.nan_to_num(view.ps_of(every)), expected, rtol=1e-6, atol=1e-9)
    fresh = utility.UtilityView.build(
        view.place_ids, view.traverse_ids, view.seq_index, view.positions, view.presence, whole.state
    )
    assert all((view.ranking(i) == fresh.ranking(i)).all() for i in every)  # what the selection cuts by


def test_compacting_a_grown_map_keeps_the_clusters_its_queries_read(target):
    """Compaction deletes the keypoints a query would not read: those of the clusters cut by each
    place's estimate against today's map, not by the stored estimate made when the place came."""
    rng = np.random.default_rng(4)
    with MapStore.create(target, sampled(refresh=0)) as store:
        grow(store, SampledMapState.load(store), rng, [4, 8, 8, 8])
        view = store.utility_view()
        every = np.arange(len(view))
        kept = view.kept(every, "es+ps")
        assert (kept != store.utility_view(fresh=False).kept(every, "es+ps")).any()
    compact_map(target, "es+ps")
    with MapStore.open(target, readonly=True) as store:
        after = store.keypoints([int(p) for p in view.place_ids])
        counts = dict(zip(*store.keypoint_counts(), strict=True))
    for row, pid in enumerate(view.place_ids):
        assert set(np.unique(after[int(pid)][1]).tolist()) <= set(np.flatnonzero(kept[row]).tolist())
        assert (counts[int(pid)][~kept[row]] == 0).all()


def test_a_sampled_map_from_before_refresh_upgrades_keeps_its_es_and_passes_the_check(target):
    rng = np.random.default_rng(2)
    with MapStore.create(target, sampled(refresh=0)) as store:  # what that release grew: no refresh
        grow(store, SampledMapState.load(store), rng, [4, 6, 6])
        index = store.place_index()
        _, pairs = store.moments()
        rows = store.utility_rows(slices=False)
    n = len(index.place_ids)
    downgrade_map(target, "0003")
    # that release stored the sum of the places' PS values as the ES sum, scaled by pairs per place
    values = rows.ps_sum / np.maximum(rows.neg_count, 1)[:, None]  # 0 without negatives
    sql_blob(target, to_blob(values.sum(0), "f8"))
    assert upgrade_map(target) == ("0003", migrate.head())
    with MapStore.open(target) as store:
        assert store.settings.utility_refresh == 2
        es_sum, _ = store.es_state()
        np.testing.assert_allclose(es_sum, values.sum(0) * pairs / n, rtol=1e-12)
        assert list(store.place_index().estimated_at) == list(index.estimated_at)  # as they were made
        assert store.utility_history()[-1]["kept"] is True
    checked(target)  # the replay makes the kept estimates as that release made them
    with MapStore.open(target) as store:
        grow(store, SampledMapState.load(store), rng, [8, 8])  # from here on the ingest refreshes
        at = store.place_index().estimated_at
    assert at.min() > index.estimated_at.min()
    checked(target)


def sql_blob(target: str, es_sum: bytes) -> None:
    """Set the ES sum behind vprdb's back, as the older release would have written it."""
    if target.endswith(".vprdb"):
        import duckdb

        with duckdb.connect(target) as con:
            con.execute("UPDATE map_meta SET es_sum = ? WHERE id = 1", [es_sum])
        return
    hexed = es_sum.hex()
    sql(target, f"UPDATE map_meta SET es_sum = decode('{hexed}', 'hex') WHERE id = 1")


def test_moving_to_the_estimator_dates_every_estimate_and_moving_back_forgets_them(target):
    rng = np.random.default_rng(3)
    with MapStore.create(target, MapSettings(num_clusters=K, utility_samples=6)) as store:
        MapUtilityState.load(store).commit(store, [make_record(rng, 0, i) for i in range(10)], ("day", ""))
        assert (store.place_index().estimated_at == 0).all()  # the exact engine dates nothing
        switch_estimator(store, "sampled", "test")
        assert (store.place_index().estimated_at == 10).all()
        assert store.utility_history()[-1]["refresh"] == 2
        grow(store, SampledMapState.load(store), rng, [3])
    checked(target)
    with MapStore.open(target) as store:
        switch_estimator(store, "exact", "test")
        assert (store.place_index().estimated_at == 0).all()


def committing_after(
    monkeypatch, name: str, other: MapStore, state: SampledMapState | MapUtilityState, rng
) -> list[int]:
    """Make the store's read `name` (a function of `vprdb.store.mapstore`) let another writer commit
    one place right after it returns, once: what a writer in another process may do between two reads."""
    import vprdb.store.mapstore as mapstore

    original, done = getattr(mapstore, name), []

    def read_then_commit(*args, **kwargs):
        out = original(*args, **kwargs)
        if not done:
            done.append(other.place_count())
            grow(other, state, rng, [1])
        return out

    monkeypatch.setattr(mapstore, name, read_then_commit)
    return done


@pytest.mark.parametrize("engine", ["sampled", "exact"])
def test_an_ingest_that_starts_while_another_writer_commits_counts_that_place_once(
    target, monkeypatch, engine
):
    """The ingest's start reads the places, then the reservoir (sampled: a map of at most M places holds
    every place in it) or the ES sums (exact); a place committed in between is caught up at the first
    commit, neither lost nor counted twice."""
    rng = np.random.default_rng(5)
    settings, loaded, read = (
        (sampled(), SampledMapState, "place_index")
        if engine == "sampled"
        else (MapSettings(num_clusters=K), MapUtilityState, "utility_rows")
    )
    with MapStore.create(target, settings) as store:
        grow(store, loaded.load(store), rng, [4])
        other = MapStore.open(target)
        done = committing_after(monkeypatch, read, other, loaded.load(other), rng)
        state = loaded.load(store)
        assert done == [4] and state.n == 4  # the places as they were when its start began
        grow(store, state, rng, [3])
        assert store.place_count() == 8
    checked(target)


def test_a_view_read_while_another_writer_commits_is_the_view_of_one_map(target, monkeypatch):
    rng = np.random.default_rng(6)
    with MapStore.create(target, sampled()) as store:
        grow(store, SampledMapState.load(store), rng, [5])
        before = store.utility_view()
        expected = before.ps_of(np.arange(len(before)))
        other = MapStore.open(target)
        done = committing_after(monkeypatch, "utility_rows", other, SampledMapState.load(other), rng)
        view = store.utility_view()
        assert done == [5] and len(view) == 5
        np.testing.assert_allclose(view.ps_of(np.arange(5)), expected, rtol=1e-12)
        assert len(store.utility_view()) == 6


def test_the_utility_check_run_while_another_writer_commits_checks_one_map(pg_database, monkeypatch):
    """PostgreSQL lets a writer commit while `vprdb utility --check` reads; its reads are of one map."""
    rng = np.random.default_rng(7)
    with MapStore.create(pg_database, sampled()) as store:
        grow(store, SampledMapState.load(store), rng, [4, 3])
    other = MapStore.open(pg_database)
    done = committing_after(monkeypatch, "utility_rows", other, SampledMapState.load(other), rng)
    report = checked(pg_database)
    assert done == [7] and report["places"] == 7
    monkeypatch.undo()
    assert checked(pg_database)["places"] == 8


def test_a_copy_made_while_another_writer_commits_is_the_copy_of_one_map(pg_database, tmp_path):
    """`vprdb copy` reads table after table; a place committed meanwhile is in none of them."""
    from vprdb.store.transfer import copy_map

    rng = np.random.default_rng(9)
    with MapStore.create(pg_database, sampled()) as store:
        grow(store, SampledMapState.load(store), rng, [4, 3])
    other = MapStore.open(pg_database)
    state, done = SampledMapState.load(other), []

    def commit_once(table: str, copied: int, total: int) -> None:
        if not done:
            done.append(table)
            grow(other, state, rng, [1])

    target = str(tmp_path / "copy.vprdb")
    copy_map(pg_database, target, commit_once)
    assert done and other.place_count() == 8
    with MapStore.open(target, readonly=True) as copy:
        assert copy.place_count() == 7
    checked(target)
