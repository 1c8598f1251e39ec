"""`copy_map`: move a map between backends (DuckDB file <-> PostgreSQL URL), losslessly.

The destination's schema is built by the same migrations (so it carries the same Alembic revision),
then every table is copied row for row with its ids, in foreign-key order, in one destination
transaction: a copy that fails leaves no half map behind. Rows are read in key ranges of bounded size,
so a large map never sits in memory whole. Sequences are moved past the copied ids.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from ..errors import VprdbError
from . import engine as eng
from . import migrate
from .schema import MAP_TABLES, keypoints, map_meta, place_clusters, place_id_seq, places, traverse_id_seq
from .schema import traverses as traverses_table
from .writer import insert_rows

Progress = Callable[[str, int, int], None]  # (table, rows copied so far, rows in the table)

# (table, the single integer column its chunks are ranged over), parents before children
_ORDER: tuple[tuple[sa.Table, sa.Column], ...] = (
    (map_meta, map_meta.c.id),
    (traverses_table, traverses_table.c.id),
    (places, places.c.id),
    (place_clusters, place_clusters.c.place_id),
    (keypoints, keypoints.c.key),
)
_SEQUENCES = ((traverse_id_seq, traverses_table.c.id), (place_id_seq, places.c.id))
CHUNK_BYTES = 32 << 20  # rows read and written per round trip: about this many bytes of blobs


@dataclass
class CopyReport:
    source: str
    destination: str
    revision: str
    rows: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0


def copy_map(src: str | Path, dst: str | Path, progress: Progress | None = None) -> CopyReport:
    """Copy the map at `src` to `dst` (a new DuckDB path, or an empty database); returns what it copied."""
    src_name, src_url = eng.resolve(src)
    dst_name, dst_url = eng.resolve(dst)
    if src_url == dst_url:
        raise VprdbError(f"{src_name}: source and destination are the same map")
    from .mapstore import MapStore  # the checks of an ordinary open: a map, at this vprdb's revision

    MapStore.open(src, readonly=True).close()
    start = time.perf_counter()
    src_engine = eng.make_engine(src_url, readonly=True)
    try:
        with (
            eng.database_errors(src_name),
            eng.connect(src_engine, src_name, readonly=True) as src_conn,
            src_conn.begin(),
        ):
            revision = migrate.current_revision(src_conn)
            rows = _into_new(dst_name, dst_url, lambda conn: _copy_all(src_conn, conn, progress, src_name))
    finally:
        src_engine.dispose()
    return CopyReport(src_name, dst_name, revision, rows, time.perf_counter() - start)


def _into_new(name: str, url: sa.URL, fill: Callable[[Connection], dict[str, int]]) -> dict[str, int]:
    """Build the schema at a new destination and `fill` it, all in one transaction (or nothing); a new
    DuckDB file appears under its name only once whole."""
    eng.claim_new_file(name, url, "copy to a new path")
    path = eng.duckdb_path(url)
    if path is None:
        return _fill_new(name, url, fill)
    with eng.new_duckdb_file(name, path, "copy to a new path") as tmp:
        return _fill_new(name, url.set(database=str(tmp)), fill)


def _fill_new(name: str, url: sa.URL, fill: Callable[[Connection], dict[str, int]]) -> dict[str, int]:
    engine = eng.make_engine(url, readonly=False)
    try:
        with eng.database_errors(name), eng.connect(engine, name, readonly=False) as conn:
            with conn.begin():
                present = set(sa.inspect(conn).get_table_names())
                if present:
                    raise VprdbError(
                        f"{name} is not empty (it holds {', '.join(sorted(present))}); "
                        "copy into an empty database"
                    )
                migrate.run_upgrade(conn)
                rows = fill(conn)
            if conn.dialect.name == "duckdb":  # everything into the file itself, none left in a WAL
                conn.exec_driver_sql("CHECKPOINT")
            return rows
    finally:
        engine.dispose()


def _copy_all(src: Connection, dst: Connection, progress: Progress | None, src_name: str) -> dict[str, int]:
    """Every table in order; what fails to read is the source's fault, what fails to write the
    destination's (each says so under its own name)."""
    counts = {}
    for table, key in _ORDER:
        with eng.database_errors(src_name):
            total = src.execute(sa.select(sa.func.count()).select_from(table)).scalar_one()
            chunks = _chunks(src, table, key)
        done = 0
        while True:
            with eng.database_errors(src_name):
                chunk = next(chunks, None)
            if chunk is None:
                break
            insert_rows(dst, table, chunk)
            done += len(chunk)
            if progress is not None:
                progress(table.name, done, total)
        copied = dst.execute(sa.select(sa.func.count()).select_from(table)).scalar_one()
        if done != total or copied != total:
            raise VprdbError(f"copy of {table.name}: {total} rows in the source, {copied} written")
        counts[table.name] = total
    assert set(counts) == set(MAP_TABLES)
    for seq, column in _SEQUENCES:
        _advance(dst, seq, dst.execute(sa.select(sa.func.coalesce(sa.func.max(column), 0))).scalar_one())
    return counts


def _row_bytes(table: sa.Table) -> sa.ColumnElement:
    blobs = [
        sa.func.coalesce(sa.func.octet_length(c), 0) for c in table.c if isinstance(c.type, sa.LargeBinary)
    ]
    return sum(blobs[1:], blobs[0]) + 64 if blobs else sa.literal(64)


def _chunks(src: Connection, table: sa.Table, key: sa.Column) -> Iterator[list[dict]]:
    """The table's rows in key order, in chunks of about CHUNK_BYTES (whole key values per chunk)."""
    sizes = src.execute(sa.select(key, sa.func.sum(_row_bytes(table))).group_by(key).order_by(key)).all()
    order = [c.asc() for c in table.primary_key.columns]
    bounds, acc = [], 0
    for value, size in sizes:
        acc += int(size)
        if acc >= CHUNK_BYTES:
            bounds.append(value)
            acc = 0
    if sizes and (not bounds or bounds[-1] != sizes[-1][0]):
        bounds.append(sizes[-1][0])
    low = None
    for high in bounds:
        where = [key <= high] + ([key > low] if low is not None else [])
        result = src.execute(sa.select(table).where(*where).order_by(*order))
        yield [dict(r._mapping) for r in result]
        low = high


def _advance(conn: Connection, seq: sa.Sequence, last: int) -> None:
    """Make the next value of `seq` greater than `last` (DuckDB has no setval: draw values instead)."""
    if last <= 0:
        return
    if conn.dialect.name == "postgresql":
        conn.execute(sa.select(sa.func.setval(seq.name, int(last))))
        return
    current = conn.execute(sa.select(seq.next_value())).scalar_one()
    if current < last:  # max() makes every row draw a value (a bare count could skip the column)
        conn.execute(
            sa.select(sa.func.max(seq.next_value())).select_from(
                sa.func.generate_series(current + 1, int(last))
            )
        )
