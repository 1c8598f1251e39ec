"""Schema revisions on real databases (DuckDB files, and PostgreSQL when a server is available): the
round trip, and maps this vprdb must refuse."""

from __future__ import annotations

import shutil

import duckdb
import pytest
import sqlalchemy as sa
from sqlalchemy.pool import NullPool

from vprdb.config import MapSettings
from vprdb.errors import VprdbError
from vprdb.store import MapStore, downgrade_map, migrate, upgrade_map
from vprdb.store.engine import resolve
from vprdb.store.schema import metadata

pytest_plugins = ["pgserver"]
SETTINGS = MapSettings()

NEXT_REVISION = '''
"""A later vprdb's schema: one more nullable column."""
import sqlalchemy as sa
from alembic import op

revision = "next"
down_revision = "{head}"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("traverses", sa.Column("note", sa.Text))


def downgrade() -> None:
    op.drop_column("traverses", "note")
'''


@pytest.fixture(params=["duckdb", "postgresql"])
def target(request, tmp_path):
    """Where a new map goes: a DuckDB file path, or a fresh PostgreSQL database (see pgserver.py)."""
    if request.param == "duckdb":
        return str(tmp_path / "city.vprdb")
    return request.getfixturevalue("pg_database")


def sql(target: str, statement: str) -> list[tuple]:
    """Run one statement on the map's database behind vprdb's back (committed)."""
    engine = sa.create_engine(resolve(target)[1], poolclass=NullPool)
    try:
        with engine.begin() as conn:
            result = conn.execute(sa.text(statement))
            return [tuple(r) for r in result] if result.returns_rows else []
    finally:
        engine.dispose()


def columns(target: str) -> dict[str, set[str]]:
    rows = sql(
        target,
        "SELECT table_name, column_name FROM information_schema.columns "
        "WHERE table_schema IN ('main', 'public')",
    )
    out: dict[str, set[str]] = {}
    for table, column in rows:
        out.setdefault(table, set()).add(column)
    return out


@pytest.fixture
def releases(tmp_path):
    """(this vprdb's migrations, the next release's: the same plus one more revision)."""
    shipped = migrate.SCRIPT_LOCATION
    newer = tmp_path / "migrations"
    shutil.copytree(shipped, newer, ignore=shutil.ignore_patterns("__pycache__"))
    (newer / "versions" / "next_traverse_note.py").write_text(NEXT_REVISION.format(head=migrate.head()))
    return shipped, newer


def run_as(monkeypatch, location) -> None:
    """From here on, vprdb behaves as the release whose migrations lie at `location`."""
    monkeypatch.setattr(migrate, "SCRIPT_LOCATION", location)


def test_base_head_base_head_round_trip(target):
    path = target
    MapStore.create(path, SETTINGS).close()
    want = {name: {c.name for c in table.c} for name, table in metadata.tables.items()}
    assert {t: c for t, c in columns(path).items() if t != "alembic_version"} == want

    downgrade_map(path, "base")
    assert set(columns(path)) == {"alembic_version"}
    assert upgrade_map(path) == ("base", migrate.head())
    assert {t: c for t, c in columns(path).items() if t != "alembic_version"} == want
    downgrade_map(path, "base")
    assert set(columns(path)) == {"alembic_version"}
    upgrade_map(path)
    # the sequences came back too: ids restart and inserts work
    sql(path, "INSERT INTO traverses (name, conditions, created_at) VALUES ('a', '', now())")
    assert sql(path, "SELECT id FROM traverses") == [(1,)]


def test_a_map_at_an_older_revision_is_refused_until_upgraded(target, releases, monkeypatch):
    shipped, newer = releases
    path = target
    store = MapStore.create(path, SETTINGS)
    with store.writer() as w:
        w.ensure_traverse("day")
    store.close()
    current = migrate.head()
    run_as(monkeypatch, newer)
    for readonly in (True, False):
        with pytest.raises(VprdbError) as err:
            MapStore.open(path, readonly=readonly)
        assert str(err.value) == (
            f"{path} is at schema revision {current}, older than this vprdb (next): "
            f"run `vprdb db upgrade {path}`"
        )
    assert upgrade_map(path) == (current, "next")
    with MapStore.open(path, readonly=True) as store:
        assert [t.name for t in store.traverses()] == ["day"]
    assert "note" in columns(path)["traverses"]
    assert upgrade_map(path) == ("next", "next")  # upgrading a current map changes nothing


def test_a_map_of_the_first_release_upgrades_with_its_places_and_gains_a_calibration(target):
    store = MapStore.create(target, SETTINGS)
    with store.writer() as w:
        w.ensure_traverse("day")
    store.close()
    downgrade_map(target, "0001")
    assert "calibration" not in columns(target)["map_meta"]
    assert upgrade_map(target) == ("0001", migrate.head())
    with MapStore.open(target) as store:
        assert [t.name for t in store.traverses()] == ["day"]
        assert store.calibration() is None
        with store.writer() as w:
            w.set_calibration({"noise_inliers": 12.0})
        assert store.calibration() == {"noise_inliers": 12.0}


def test_a_map_from_before_the_estimator_upgrades_to_the_exact_engine_and_never_switches(target):
    store = MapStore.create(target, MapSettings(utility_switch_at=50))
    with store.writer() as w:
        w.ensure_traverse("day")
    store.close()
    downgrade_map(target, "0002")  # what a map of that release holds: no estimator in its settings
    assert "utility_engine" not in columns(target)["map_meta"]
    assert upgrade_map(target) == ("0002", migrate.head())
    with MapStore.open(target, readonly=True) as store:
        assert [t.name for t in store.traverses()] == ["day"]
        assert store.settings.utility_estimator == "exact"
        assert store.settings.utility_switch_at is None
        assert store.utility_engine() == "exact"


def test_a_map_from_a_newer_vprdb_is_refused(target, releases, monkeypatch):
    shipped, newer = releases
    path = target
    run_as(monkeypatch, newer)
    MapStore.create(path, SETTINGS).close()
    run_as(monkeypatch, shipped)
    for opener in (
        lambda: MapStore.open(path),
        lambda: MapStore.open(path, readonly=True),
        lambda: upgrade_map(path),
    ):
        with pytest.raises(VprdbError, match=r"at schema revision next, made by a newer vprdb"):
            opener()


def test_a_map_stamped_with_an_unknown_revision_is_refused(target):
    MapStore.create(target, SETTINGS).close()
    sql(target, "UPDATE alembic_version SET version_num = 'f00dcafe'")
    with pytest.raises(VprdbError) as err:
        MapStore.open(target, readonly=True)
    assert str(err.value) == f"{target} is at schema revision f00dcafe, made by a newer vprdb: upgrade vprdb"


@pytest.mark.parametrize("kind", ["text", "empty", "other-database"])
def test_a_file_that_is_not_a_map_is_refused_and_left_alone(tmp_path, kind):
    path = tmp_path / "notes.vprdb"
    if kind == "text":
        path.write_text("shopping list\n" * 500)
    elif kind == "empty":
        path.write_bytes(b"")
    else:
        with duckdb.connect(str(path)) as con:
            con.execute("CREATE TABLE sales (id INTEGER)")
    before = path.read_bytes()
    for opener in (
        lambda: MapStore.open(path),
        lambda: MapStore.open(path, readonly=True),
        lambda: upgrade_map(path),
    ):
        with pytest.raises(VprdbError) as err:
            opener()
        assert str(err.value) == f"{path} is not a vprdb map"
    assert path.read_bytes() == before


def test_a_database_url_that_holds_no_map_is_refused(tmp_path):
    engine = sa.create_engine(f"duckdb:///{tmp_path / 'plain.duckdb'}")
    with engine.begin() as conn:
        conn.execute(sa.text("CREATE TABLE sales (id INTEGER)"))
    engine.dispose()
    url = f"duckdb:///{tmp_path / 'plain.duckdb'}"
    with pytest.raises(VprdbError, match="is not a vprdb map"):
        MapStore.open(url)


def test_an_empty_postgresql_database_is_not_a_map(pg_database):
    for opener in (
        lambda: MapStore.open(pg_database),
        lambda: MapStore.open(pg_database, readonly=True),
        lambda: upgrade_map(pg_database),
    ):
        with pytest.raises(VprdbError) as err:
            opener()
        assert str(err.value) == f"{pg_database} is not a vprdb map"
    assert sql(
        pg_database, "SELECT count(*) FROM information_schema.tables WHERE table_schema = 'public'"
    ) == [(0,)]
