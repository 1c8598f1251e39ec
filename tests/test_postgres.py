"""A map moves between backends (DuckDB file <-> PostgreSQL) without losing or changing anything."""

from __future__ import annotations

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.pool import NullPool
from test_store import SETTINGS, K, make_record

from vprdb.errors import VprdbError
from vprdb.store import MapStore, transfer
from vprdb.store.engine import resolve
from vprdb.store.schema import metadata
from vprdb.store.transfer import copy_map

pytest_plugins = ["pgserver"]


def dump(target: str) -> dict[str, list[tuple]]:
    """Every row of every table (the Alembic revision included), in key order."""
    engine = sa.create_engine(resolve(target)[1], poolclass=NullPool)
    try:
        with engine.connect() as conn:
            out = {
                name: [tuple(r) for r in conn.execute(sa.select(t).order_by(*t.primary_key.columns))]
                for name, t in metadata.tables.items()
            }
            out["alembic_version"] = conn.execute(sa.text("SELECT version_num FROM alembic_version")).all()
            return out
    finally:
        engine.dispose()


def build(target: str) -> list[int]:
    """Two traverses, their places, a vocabulary, a GPS origin, model versions and utility sums."""
    rng = np.random.default_rng(11)
    store = MapStore.create(target, SETTINGS)
    ids = []
    with store.writer() as w:
        w.set_vocabulary(rng.standard_normal((K, 8)).astype(np.float32))
        w.set_geo_origin(-27.47, 153.02)
        w.set_model_versions({"xfeat": "0.1.4", "effnet": "sha256:abc"})
        for name, conditions in (("day", "sunny"), ("x'); DROP TABLE places; --", "night, 'rain'")):
            tid = w.ensure_traverse(name, conditions)
            ids += w.add_places([make_record(rng, tid, i) for i in range(4)])
        w.add_utility(np.array(ids[:3]), rng.random((3, K)), np.array([1, 2, 3]))
        w.set_es(rng.random(K) * 7, len(ids))
    store.close()
    return ids


def test_a_map_copied_to_postgresql_and_back_is_identical(tmp_path, pg_database, monkeypatch):
    monkeypatch.setattr(transfer, "CHUNK_BYTES", 4000)  # several chunks per table, as in a big map
    original = str(tmp_path / "city.vprdb")
    ids = build(original)
    want = dump(original)
    assert len(want["places"]) == 8 and len(want["keypoints"]) > 8

    seen = []
    report = copy_map(original, pg_database, progress=lambda *a: seen.append(a))
    assert report.rows == {name: len(rows) for name, rows in want.items() if name != "alembic_version"}
    assert report.revision == want["alembic_version"][0][0]
    assert ("keypoints", len(want["keypoints"]), len(want["keypoints"])) in seen
    assert len([s for s in seen if s[0] == "places"]) > 1
    assert dump(pg_database) == want

    back = str(tmp_path / "back.vprdb")
    copy_map(pg_database, back)
    assert dump(back) == want

    for target in (pg_database, back):  # the domain reads agree too, and the copy takes new places
        with MapStore.open(target) as store, MapStore.open(original, readonly=True) as ref:
            got, exp = store.utility_rows(), ref.utility_rows()
            for field in ("place_ids", "positions", "presence", "vlad", "residuals", "ps_sum", "neg_count"):
                np.testing.assert_array_equal(getattr(got, field), getattr(exp, field))
            np.testing.assert_array_equal(store.es_state()[0], ref.es_state()[0])
            np.testing.assert_array_equal(store.vocabulary(), ref.vocabulary())
            for pid, (feats, clusters) in store.keypoints(ids).items():
                ref_feats, ref_clusters = ref.keypoints([pid])[pid]
                np.testing.assert_array_equal(clusters, ref_clusters)
                np.testing.assert_array_equal(feats.descriptors, ref_feats.descriptors)
                np.testing.assert_array_equal(feats.keypoints, ref_feats.keypoints)
            with store.writer() as w:
                [new] = w.add_places([make_record(np.random.default_rng(3), got.traverse_ids[0], 99)])
                assert new > max(ids)
                assert w.ensure_traverse("dusk") > len(want["traverses"])


def test_copy_refuses_a_destination_that_is_not_empty_and_leaves_it_alone(tmp_path, pg_database):
    original = str(tmp_path / "city.vprdb")
    build(original)
    other = str(tmp_path / "other.vprdb")
    MapStore.create(other, SETTINGS).close()
    before = dump(other)
    with pytest.raises(VprdbError, match="already exists"):
        copy_map(original, other)
    assert dump(other) == before

    engine = sa.create_engine(pg_database)
    with engine.begin() as conn:
        conn.execute(sa.text("CREATE TABLE sales (id INTEGER)"))
    engine.dispose()
    with pytest.raises(VprdbError) as err:
        copy_map(original, pg_database)
    assert str(err.value) == f"{pg_database} is not empty (it holds sales); copy into an empty database"
    with pytest.raises(VprdbError, match="same map"):
        copy_map(original, original)
    with pytest.raises(VprdbError, match="is not a vprdb map"):
        copy_map(pg_database, str(tmp_path / "nothing.vprdb"))
    assert not (tmp_path / "nothing.vprdb").exists()
