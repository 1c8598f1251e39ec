"""A large map's compressed global index stored in the map: fitted once, a code per place written with
the place, read back by queries instead of fitted and projected at their start (real DuckDB files, and
PostgreSQL where the test says so)."""

from __future__ import annotations

import numpy as np
import pytest
import sqlalchemy as sa
from conftest import run_cli
from test_store import SETTINGS, make_record

from vprdb.store import MapStore
from vprdb.store.compressed_index import CompressedIndex
from vprdb.store.schema import place_codes
from vprdb.store.transfer import copy_map

CONF = {"dim": 32, "coarse_dim": 16, "probe": 4}
pytest_plugins = ["pgserver"]


def grow(store: MapStore, rng: np.random.Generator, n: int) -> list:
    """n more random places on one traverse; their records."""
    records = []
    with store.writer() as w:
        traverse = w.ensure_traverse("route")
        start = store.place_count()
        records = [make_record(rng, traverse, start + i, n_kpts=8) for i in range(n)]
        w.add_places(records)
    return records


def vlads(store: MapStore) -> tuple[np.ndarray, np.ndarray]:
    index = store.global_index(exact_below=10**9)
    return index.place_ids, index.vectors


def search(index, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return index.search(queries, 10)


@pytest.fixture(params=["duckdb", "postgresql"])
def target(request, tmp_path):
    if request.param == "duckdb":
        return str(tmp_path / "coded.vprdb")
    return request.getfixturevalue("pg_database")


@pytest.fixture
def map_of_300(tmp_path) -> MapStore:
    store = MapStore.create(str(tmp_path / "large.vprdb"), SETTINGS)
    grow(store, np.random.default_rng(0), 300)
    return store


def test_a_stored_index_answers_as_its_model_filled_with_every_place(map_of_300):
    store = map_of_300
    with store:
        assert store.index_status() == (None, 0, 300) and store.index_due(above=100)
        fitted, coded = store.store_global_index()
        assert (fitted, coded) == (True, 300)
        assert store.index_status() == (300, 300, 300) and not store.index_due(above=100)
        model, fitted_at = store.stored_index()
        ids, vectors = vlads(store)
        fresh = CompressedIndex.from_model(model)
        fresh.add(ids, vectors)
        stored = store.global_index(exact_below=100)
        queries = vectors[::37] + 0.01
        for got, want in zip(search(stored, queries), search(fresh, queries), strict=True):
            np.testing.assert_array_equal(got, want)
        assert len(stored) == 300


def test_places_stored_after_the_index_get_their_code_with_them(target):
    """On DuckDB and PostgreSQL: the writer codes each new place in the place's own transaction."""
    rng = np.random.default_rng(1)
    with MapStore.create(target, SETTINGS) as store:
        grow(store, rng, 120)
        store.store_global_index()
        late = grow(store, rng, 40)
        assert store.index_status() == (120, 160, 160)
        index = store.global_index(exact_below=100)
        found, _ = index.search(np.stack([r.description.vlad for r in late[:5]]), 1)
        ids, _ = vlads(store)
        np.testing.assert_array_equal(found[:, 0], ids[120:125])


def test_places_without_a_code_are_projected_at_read_and_coded_by_the_next_store(map_of_300):
    store = map_of_300
    with store:
        store.store_global_index()
        whole = store.global_index(exact_below=100)
        with store.writer() as w:  # as places stored before the model, or by an older vprdb, are
            w._conn.execute(sa.delete(place_codes).where(place_codes.c.place_id % 10 == 0))
        assert store.index_status() == (300, 270, 300) and store.index_due(above=100)
        partial = store.global_index(exact_below=100)
        _, vectors = vlads(store)
        (got, got_d), (want, want_d) = search(partial, vectors[:20]), search(whole, vectors[:20])
        np.testing.assert_array_equal(got, want)
        # the same rows, filed in another order; a code projected alone and one projected in a batch
        # differ in float32's last bits (the BLAS kernel blocks them differently)
        np.testing.assert_allclose(got_d, want_d, rtol=1e-6, atol=1e-5)
        assert store.store_global_index() == (False, 30)
        assert store.index_status() == (300, 300, 300)


def test_a_refit_replaces_the_model_and_every_code(map_of_300):
    store = map_of_300
    with store:
        store.store_global_index()
        grow(store, np.random.default_rng(2), 100)
        assert store.stored_index()[1] == 300
        assert store.store_global_index(refit=True) == (True, 400)
        assert store.index_status() == (400, 400, 400)


def test_an_index_fitted_without_the_stored_model_is_the_map_sample_fit(map_of_300):
    """A map without a stored index (or a caller with its own settings) fits one, as before."""
    store = map_of_300
    with store:
        fitted = store.global_index(exact_below=100, conf=CONF)
        again = store.global_index(exact_below=100, conf=CONF)
        _, vectors = vlads(store)
        for a, b in zip(search(fitted, vectors[:10]), search(again, vectors[:10]), strict=True):
            np.testing.assert_array_equal(a, b)
        assert store.stored_index() is None


def test_a_copy_keeps_the_stored_index(map_of_300, tmp_path):
    with map_of_300 as store:
        store.store_global_index()
        model, _ = store.stored_index()
    copy = str(tmp_path / "copy.vprdb")
    copy_map(map_of_300.target, copy)
    with MapStore.open(copy, readonly=True) as store:
        assert store.index_status() == (300, 300, 300)
        np.testing.assert_array_equal(store.stored_index()[0].components, model.components)


def test_vprdb_index_stores_it_and_info_says_so(map_of_300):
    path = map_of_300.target
    map_of_300.close()
    assert "global index: exact scan" in run_cli("info", path).stderr
    out = run_cli("index", path).stderr
    assert "fitted the global index on a sample of the map and stored it: 300 places coded" in out
    assert "queries scan every descriptor exactly" in out
    again = run_cli("index", path).stderr
    assert "global index: 0 places coded (300 in the map" in again
    assert "fitted the global index" in run_cli("index", path, "--refit").stderr
    info = run_cli("info", path, "--json").stdout
    assert '"fitted_at": 300' in info and '"coded": 300' in info


def test_vprdb_index_refuses_a_missing_or_empty_map_in_one_line(tmp_path):
    missing = str(tmp_path / "none.vprdb")
    out = run_cli("index", missing, check=False)
    assert out.returncode == 1 and out.stderr.strip().splitlines() == [f"error: map {missing} does not exist"]
    empty = str(tmp_path / "empty.vprdb")
    MapStore.create(empty, SETTINGS).close()
    out = run_cli("index", empty, check=False)
    assert out.returncode == 1
    assert out.stderr.strip().splitlines() == [f"error: {empty}: a global index needs at least 2 places"]
    with MapStore.open(empty, readonly=True) as store:
        assert store.index_status() == (None, 0, 0)
