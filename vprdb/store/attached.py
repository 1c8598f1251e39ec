"""Read-only DuckDB connections that share one in-memory DuckDB instance per process.

A reader holds a map file only while it reads (see `engine`), so a query opens a connection for every
frame that needs something from the map. A new DuckDB instance costs 30-40 ms whatever the file (an
in-memory one too: most of it is the instance, not the file), while attaching a file to an instance
that already exists costs a few. Here the instance lives for the process; a map is attached read-only
while at least one connection uses it and detached when the last one closes, which releases the file
to other processes as closing an instance did.

One attachment per file, however it is named (links, URLs): POSIX file locks belong to the process, so
detaching a second attachment of a file would drop the lock under the first one's reads.
"""

from __future__ import annotations

import itertools
import os
import threading

import duckdb
from duckdb_engine import ConnectionWrapper

_lock = threading.Lock()
_instance: duckdb.DuckDBPyConnection | None = None
# the file (device, inode), or its path where it cannot be read -> (catalog alias, open connections)
_attached: dict[object, tuple[str, int]] = {}
_aliases = itertools.count()


class AttachedConnection(ConnectionWrapper):
    """A cursor of the shared instance whose default catalog is the attached map; closing it lets the
    map go once no other connection uses it."""

    def __init__(self, cursor: duckdb.DuckDBPyConnection, key: object) -> None:
        super().__init__(cursor)
        self._key = key

    def close(self) -> None:
        if self.closed:
            return
        try:
            super().close()
        finally:
            _release(self._key)


def connect_read_only(path: str) -> AttachedConnection:
    """A read-only connection to the DuckDB file at `path` (raises DuckDB's own errors, as
    `duckdb.connect` would: a missing file, another process's lock, a damaged file)."""
    global _instance
    key = file_identity(path) or path  # unreadable: the attach refuses it with DuckDB's own error
    with _lock:
        if _instance is None:
            _instance = duckdb.connect(":memory:")
            # The allocator otherwise keeps what a big read freed (a 100k-place map's utility view): the
            # query then peaked at 976-1025 MB, against 771 with an instance per connection, 732-746 so.
            _instance.execute("SET allocator_bulk_deallocation_flush_threshold = '0MB'")
        alias, users = _attached.get(key, ("", 0))
        if not users:
            alias = f"map_{next(_aliases)}"
            _instance.execute(f"ATTACH {_literal(path)} AS {alias} (READ_ONLY)")
        _attached[key] = (alias, users + 1)
        cursor = _instance.cursor()
    try:
        cursor.execute(f"USE {alias}")
    except BaseException:
        cursor.close()
        _release(key)
        raise
    return AttachedConnection(cursor, key)


def file_identity(path: str | os.PathLike) -> tuple[int, int] | None:
    """(device, inode) of a file, the same through every link to it; None where it cannot be read."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _release(key: object) -> None:
    with _lock:
        alias, users = _attached[key]
        if users > 1:
            _attached[key] = (alias, users - 1)
            return
        del _attached[key]
        if _instance is not None:
            _instance.execute(f"DETACH {alias}")


def _literal(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"
