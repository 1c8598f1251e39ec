"""Where a map lives: a DuckDB file path or any SQLAlchemy URL, and how to connect to it.

DuckDB lets one process hold a file read-write and shuts every other process out, even readers, so
DuckDB engines use `NullPool`: the file is held only while a connection is open (one read, or one
writer transaction), and other processes get in between. Read-only connections attach the file to one
in-memory instance per process (`attached`): a few ms a connection instead of a new instance's 30-40.
PostgreSQL keeps an ordinary pool.
"""

from __future__ import annotations

import os
import secrets
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import duckdb
import sqlalchemy as sa
from sqlalchemy.engine import URL, Connection, Engine
from sqlalchemy.pool import NullPool

from ..errors import MapBusyError, MapDamagedError, VprdbError
from .attached import connect_read_only
from .blobs import BlobError

BUSY_WAIT_S = 2.0  # how long an opener waits for another process's transaction before giving up
_DUCKDB_MAGIC = b"DUCK"  # bytes 8..12 of every DuckDB database file
# What DuckDB says of a file whose bytes are not what it wrote (cut short, overwritten, flipped).
_DAMAGE_SIGNS = (
    "Corrupt database file",
    "checksum",
    "Could not read enough bytes",
    "Serialization Error",
    "INTERNAL Error",
    "not a valid DuckDB database file",
    "Catalog Error",  # a table or column of the schema is gone
)
# What says the disk or the file's permissions failed, not the map.
_IO_SIGNS = ("No space left", "Permission denied", "Read-only file system", "Disk quota")
_PG_DRIVER = "postgresql+psycopg"  # the PostgreSQL driver vprdb installs (psycopg 3)


def resolve(target: str | Path) -> tuple[str, URL]:
    """(display name, URL) of a map target: a path means a DuckDB file.

    URLs name DuckDB or PostgreSQL: `postgres://` and `postgresql://` mean psycopg 3, the driver vprdb
    installs. Anything else is refused here, before a driver could make a file of it (sqlite:// would).
    """
    text = str(target)
    if "://" in text:
        try:
            url = sa.make_url(text)
        except sa.exc.ArgumentError as e:
            raise VprdbError(f"{text}: not a database URL ({e})") from None
        shown = text if url.password is None else url.render_as_string(hide_password=True)
        if url.drivername in ("postgres", "postgresql", "postgres+psycopg"):
            url = url.set(drivername=_PG_DRIVER)
        if url.drivername == "duckdb" and url.database in (None, "", ":memory:"):
            raise VprdbError(f"{shown}: an in-memory database keeps nothing; give a file path")
        if url.drivername not in (_PG_DRIVER, "duckdb"):
            raise VprdbError(
                f"{shown}: {url.drivername} is not supported "
                f"(a map is a DuckDB file path, or a {_PG_DRIVER}:// or postgres:// URL)"
            )
        return shown, url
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
        if path.exists() or path.is_symlink():
            raise VprdbError(f"{name} already exists; {hint}")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise VprdbError(f"{name}: cannot make its folder ({e.strerror or e})") from None


@contextmanager
def new_duckdb_file(name: str, path: Path, hint: str) -> Iterator[Path]:
    """A new DuckDB file appears whole or not at all: it is built under a hidden name in the same
    folder, and linked to `path` only once the caller's block is done (a hard link refuses to overwrite
    a file someone made meanwhile). A run killed midway leaves only the hidden file, removed by the
    next creation in that folder."""
    _remove_abandoned(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.creating")
    try:
        yield tmp
        if tmp.with_name(tmp.name + ".wal").exists():
            raise VprdbError(f"{name}: the new map was not checkpointed; nothing was made")
        try:
            os.link(tmp, path)
        except FileExistsError:
            raise VprdbError(f"{name} already exists (made meanwhile by another process); {hint}") from None
        except OSError:  # a file system without hard links: a rename, after one more look
            if path.exists():
                raise VprdbError(f"{name} already exists; {hint}") from None
            os.rename(tmp, path)
    finally:
        for p in (tmp, tmp.with_name(tmp.name + ".wal")):
            p.unlink(missing_ok=True)


def _remove_abandoned(path: Path) -> None:
    """Hidden files of creations whose process is gone (killed before it could clean up)."""
    for old in path.parent.glob(f".{path.name}.*.creating*"):
        pid = old.name[len(path.name) + 2 :].split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            old.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # alive, owned by someone else
        return True
    return True


def make_engine(url: URL, readonly: bool) -> Engine:
    if is_duckdb(url):
        path = duckdb_path(url)
        if readonly and path is not None:
            return sa.create_engine(url, poolclass=NullPool, creator=lambda: connect_read_only(str(path)))
        return sa.create_engine(url, poolclass=NullPool, connect_args={"read_only": readonly})
    return sa.create_engine(url, pool_pre_ping=True)


def _is_lock_conflict(error: BaseException) -> bool:
    text = str(error)
    return "Could not set lock" in text or "Conflicting lock" in text


def _reason(error: BaseException) -> str:
    orig = getattr(error, "orig", None) or error
    return (str(orig).strip().splitlines() or [type(orig).__name__])[0]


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
                reason = _reason(e)
                if engine.dialect.name == "duckdb" and _damaged(reason):
                    raise MapDamagedError(name, reason) from None
                raise VprdbError(f"{name}: cannot open the map ({reason})") from None
            if time.monotonic() >= deadline:
                raise MapBusyError(f"map {name} is in use by another writer") from None
            time.sleep(delay)
            delay = min(delay * 2, 0.4)
    if readonly and engine.dialect.name == "postgresql":
        conn = conn.execution_options(postgresql_readonly=True)
    return conn


def read_one_snapshot(conn: Connection) -> None:
    """Make the transaction just begun on `conn` read one snapshot of the database in all its statements
    (PostgreSQL's default, READ COMMITTED, sees each statement's own; DuckDB's transactions always do)."""
    if conn.dialect.name == "postgresql":
        conn.execute(sa.text("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ"))


def _damaged(reason: str) -> bool:
    if any(sign in reason for sign in _IO_SIGNS):
        return False
    gone = reason.startswith(("relation ", "column ")) and "does not exist" in reason  # PostgreSQL
    return gone or any(sign in reason for sign in _DAMAGE_SIGNS)


@contextmanager
def database_errors(name: str) -> Iterator[None]:
    """What goes wrong inside a map's connection, as one line.

    A connection that breaks mid-work (server stopped, network gone, disk error) rolls the open
    transaction back, so what was committed before is whole and a re-run picks up from there. Bytes
    that no longer read as a map (a cut or overwritten file, a table gone, an array of the wrong size)
    say the map is damaged.
    """
    try:
        yield
    except BlobError as e:
        raise MapDamagedError(name, str(e)) from None
    except (duckdb.InterruptException, RuntimeError) as e:
        # DuckDB turns Ctrl-C during one of its queries into an exception of its own: an interrupt still
        if isinstance(e, duckdb.InterruptException) or "interrupted" in str(e).lower():
            raise KeyboardInterrupt from None
        raise
    except duckdb.Error as e:  # from the raw connection that bulk reads and writes go through
        reason = _reason(e)
        if _is_lock_conflict(reason):
            raise MapBusyError(f"map {name} is in use by another writer") from None
        if _damaged(reason):
            raise MapDamagedError(name, reason) from None
        if isinstance(e, duckdb.IOException):
            raise VprdbError(
                f"map {name}: reading or writing the file failed ({reason}); "
                "the open transaction was rolled back, committed places are kept"
            ) from None
        raise
    except sa.exc.DBAPIError as e:
        if isinstance(e.orig, duckdb.InterruptException):
            raise KeyboardInterrupt from None
        reason = _reason(e)
        if _is_lock_conflict(reason):
            raise MapBusyError(f"map {name} is in use by another writer") from None
        if _damaged(reason):
            raise MapDamagedError(name, reason) from None
        if isinstance(e, sa.exc.OperationalError | sa.exc.InterfaceError):
            raise VprdbError(
                f"map {name}: the database connection failed ({reason}); "
                "the open transaction was rolled back, committed places are kept"
            ) from None
        raise


def utf8(text: str) -> str:
    """Text any backend stores: bytes of a non-UTF-8 file name (surrogate escapes) become \\xNN."""
    try:
        return text.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
    except UnicodeEncodeError:  # a lone surrogate that is no escaped byte
        return text.encode("utf-8", "backslashreplace").decode("utf-8")
