"""Alembic, configured in code: the schema revision of a map, and moving a map between revisions.

The scripts live in `<repo>/migrations` (found next to the `vprdb` package). DuckDB has no Alembic
dialect of its own; `DuckDBImpl` gives it one (its DDL is transactional).
"""

from __future__ import annotations

from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.ddl.impl import DefaultImpl
from alembic.script import ScriptDirectory
from alembic.util.exc import CommandError
from sqlalchemy.engine import Connection

from ..errors import VprdbError
from . import engine as eng

SCRIPT_LOCATION = Path(__file__).resolve().parents[2] / "migrations"
VERSION_TABLE = "alembic_version"
BASE = "base"


class DuckDBImpl(DefaultImpl):
    __dialect__ = "duckdb"
    transactional_ddl = True


def alembic_config(connection: Connection | None = None, location: Path | None = None) -> Config:
    """An Alembic config that runs on `connection` (inside the caller's transaction)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(location or SCRIPT_LOCATION))
    cfg.attributes["connection"] = connection
    return cfg


@lru_cache(maxsize=4)
def _scripts(location: str) -> ScriptDirectory:
    return ScriptDirectory.from_config(alembic_config(location=Path(location)))


def scripts() -> ScriptDirectory:
    return _scripts(str(SCRIPT_LOCATION))


def head() -> str:
    return scripts().get_current_head()


def is_known(revision: str) -> bool:
    if revision == BASE:
        return True
    try:
        return scripts().get_revision(revision) is not None
    except CommandError:
        return False


def current_revision(conn: Connection) -> str | None:
    """The map's revision; None when the database has no version table (it is not a vprdb map)."""
    if not sa.inspect(conn).has_table(VERSION_TABLE):
        return None
    rows = conn.execute(sa.text(f"SELECT version_num FROM {VERSION_TABLE}")).scalars().all()
    return rows[0] if rows else BASE


def check_revision(name: str, revision: str | None) -> None:
    """Refuse a database that is not a map, or a map this vprdb cannot read as it is."""
    if revision is None:
        raise VprdbError(f"{name} is not a vprdb map")
    if not is_known(revision):
        raise VprdbError(f"{name} is at schema revision {revision}, made by a newer vprdb: upgrade vprdb")
    if revision != head():
        raise VprdbError(
            f"{name} is at schema revision {revision}, older than this vprdb ({head()}): "
            f"run `vprdb db upgrade {name}`"
        )


def run_upgrade(conn: Connection, revision: str = "head") -> None:
    command.upgrade(alembic_config(conn), revision)


@contextmanager
def _existing_map(target: str | Path):
    """A read-write connection in a transaction, to a database that already exists."""
    name, url = eng.resolve(target)
    path = eng.duckdb_path(url)
    if path is not None and not path.exists():
        raise VprdbError(f"map {name} does not exist")
    if path is not None and not eng.looks_like_duckdb_file(path):
        raise VprdbError(f"{name} is not a vprdb map")
    engine = eng.make_engine(url, readonly=False)
    try:
        with eng.database_errors(name), eng.connect(engine, name, readonly=False) as conn, conn.begin():
            yield name, conn
    finally:
        engine.dispose()


def upgrade_map(target: str | Path) -> tuple[str, str]:
    """Migrate a map to this vprdb's schema; (from revision, to revision)."""
    with _existing_map(target) as (name, conn):
        before = current_revision(conn)
        if before is None:
            raise VprdbError(f"{name} is not a vprdb map")
        if not is_known(before):
            raise VprdbError(f"{name} is at schema revision {before}, made by a newer vprdb: upgrade vprdb")
        run_upgrade(conn)
        return before, head()


def downgrade_map(target: str | Path, revision: str = BASE) -> None:
    """Migrate a map down to `revision` (base drops every table; for tests and maintenance)."""
    with _existing_map(target) as (name, conn):
        if current_revision(conn) is None:
            raise VprdbError(f"{name} is not a vprdb map")
        command.downgrade(alembic_config(conn), revision)
