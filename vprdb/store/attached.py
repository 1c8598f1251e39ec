"""Read-only DuckDB connections that share one in-memory DuckDB instance per process.

A reader holds a map file only while it reads (see `engine`), so a query opens a connection for every
frame that needs something from the map. A new DuckDB instance costs 30-40 ms whatever the file (an
in-memory one too: most of it is the instance, not the file), while attaching a file to an instance
that already exists costs a few. Here the instance lives for the process; a map is attached read-only
while at least one connection uses it and detached when the last one closes, which releases the file
to other processes as closing an instance did.

One attachment per file (by its real path): POSIX file locks belong to the process, so detaching a
second attachment of a file would drop the lock under the first one's reads.
"""

from __future__ import annotations

import itertools
import os
import threading

import duckdb
from duckdb_engine import ConnectionWrapper

_lock = threading.Lock()
_instance: duckdb.DuckDBPyConnection | None = None
_attached: dict[str, tuple[str, int]] = {}  # file path -> (catalog alias, open connections)
_aliases = itertools.count()


class AttachedConnection(ConnectionWrapper):
    """A cursor of the shared instance whose default catalog is the attached map; closing it lets the
    map go once no other connection uses it."""

    def __init__(self, cursor: duckdb.DuckDBPyConnection, path: str) -> None:
        super().__init__(cursor)
        self._path = path

    def close(self) -> None:
        if self.closed:
            return
        try:
            super().close()
        finally:
            _release(self._path)


def connect_read_only(path: str) -> AttachedConnection:
    """A read-only connection to the DuckDB file at `path` (raises DuckDB's own errors, as
    `duckdb.connect` would: a missing file, another process's lock, a damaged file)."""
    global _instance
    path = os.path.realpath(path)  # a file reached through a link is still one attachment
    with _lock:
        if _instance is None:
            _instance = duckdb.connect(":memory:")
            # The allocator otherwise keeps what a big read freed (a 100k-place map's utility view): the
            # query then peaked at 976-1025 MB, against 771 with an instance per connection, 732-746 so.
            _instance.execute("SET allocator_bulk_deallocation_flush_threshold = '0MB'")
        alias, users = _attached.get(path, ("", 0))
        if not users:
            alias = f"map_{next(_aliases)}"
            _instance.execute(f"ATTACH {_literal(path)} AS {alias} (READ_ONLY)")
        _attached[path] = (alias, users + 1)
        cursor = _instance.cursor()
    try:
        cursor.execute(f"USE {alias}")
    except BaseException:
        cursor.close()
        _release(path)
        raise
    return AttachedConnection(cursor, path)


def _release(path: str) -> None:
    with _lock:
        alias, users = _attached[path]
        if users > 1:
            _attached[path] = (alias, users - 1)
            return
        del _attached[path]
        if _instance is not None:
            _instance.execute(f"DETACH {alias}")


def _literal(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"
