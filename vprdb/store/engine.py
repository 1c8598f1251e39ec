"""Where a map lives: a DuckDB file path or any SQLAlchemy URL, and how to connect to it.

DuckDB lets one process hold a file read-write and shuts every other process out, even readers, so
DuckDB engines use `NullPool`: the file is held only while a connection is open (one read, or one
writer transaction), and other processes get in between. PostgreSQL keeps an ordinary pool.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.engine import URL, Connection, Engine
from sqlalchemy.pool import NullPool

from ..errors import MapBusyError, VprdbError

BUSY_WAIT_S = 2.0  # how long an opener waits for another process's transaction before giving up
_DUCKDB_MAGIC = b"DUCK"  # bytes 8..12 of every DuckDB database file


def resolve(target: str | Path) -> tuple[str, URL]:
    """(display name, URL) of a map target: a path means a DuckDB file."""
    text = str(target)
    if "://" in text:
        try:
            return text, sa.make_url(text)
        except sa.exc.ArgumentError as e:
            raise VprdbError(f"{text}: not a database URL ({e})") from None
    path = Path(text).expanduser().resolve()
    return text, URL.create("duckdb", database=str(path))


def is_duckdb(url: URL) -> bool:
    return url.get_backend_name() == "duckdb"


def duckdb_path(url: URL) -> Path | None:
    return Path(url.database) if is_duckdb(url) and url.database not in (None, ":memory:") else None


def looks_like_duckdb_file(path: Path) -> bool:
    """Checked before DuckDB touches the file: opening read-write would turn an empty file into a database."""
    try:
        with path.open("rb") as f:
            head = f.read(12)
    except OSError:
        return False
    return head[8:12] == _DUCKDB_MAGIC


def claim_new_file(name: str, url: URL, hint: str) -> None:
    """A new DuckDB map must not overwrite a file; its folder is made. Other backends: nothing to do."""
    path = duckdb_path(url)
    if path is not None:
        if path.exists():
            raise VprdbError(f"{name} already exists; {hint}")
        path.parent.mkdir(parents=True, exist_ok=True)


def make_engine(url: URL, readonly: bool) -> Engine:
    if is_duckdb(url):
        return sa.create_engine(url, poolclass=NullPool, connect_args={"read_only": readonly})
    return sa.create_engine(url, pool_pre_ping=True)


def _is_lock_conflict(error: BaseException) -> bool:
    text = str(error)
    return "Could not set lock" in text or "Conflicting lock" in text


def connect(engine: Engine, name: str, readonly: bool, wait_s: float = BUSY_WAIT_S) -> Connection:
    """A connection, waiting up to `wait_s` while another process holds a DuckDB file."""
    deadline = time.monotonic() + wait_s
    delay = 0.05
    while True:
        try:
            conn = engine.connect()
            break
        except sa.exc.DBAPIError as e:
            if not _is_lock_conflict(e.orig if e.orig is not None else e):
                raise VprdbError(f"{name}: cannot open the map ({str(e.orig).splitlines()[0]})") from None
            if time.monotonic() >= deadline:
                raise MapBusyError(f"map {name} is in use by another writer") from None
            time.sleep(delay)
            delay = min(delay * 2, 0.4)
    if readonly and engine.dialect.name == "postgresql":
        conn = conn.execution_options(postgresql_readonly=True)
    return conn


@contextmanager
def database_errors(name: str) -> Iterator[None]:
    """A connection that breaks mid-work (server stopped, network gone, disk error) as one line.

    The open transaction is rolled back by the database, so what was committed before is whole and
    a re-run picks up from there.
    """
    try:
        yield
    except (sa.exc.OperationalError, sa.exc.InterfaceError) as e:
        reason = str(e.orig if e.orig is not None else e).strip().splitlines()[0]
        raise VprdbError(
            f"map {name}: the database connection failed ({reason}); "
            "the open transaction was rolled back, committed places are kept"
        ) from None


def utf8(text: str) -> str:
    """Text any backend stores: bytes of a non-UTF-8 file name (surrogate escapes) become \\xNN."""
    try:
        return text.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
    except UnicodeEncodeError:  # a lone surrogate that is no escaped byte
        return text.encode("utf-8", "backslashreplace").decode("utf-8")
