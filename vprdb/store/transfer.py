"""`copy_map`: move a map between backends (DuckDB file <-> PostgreSQL URL), losslessly.

The destination's schema is built by the same migrations (so it carries the same Alembic revision),
then every table is copied row for row with its ids, in foreign-key order, in one destination
transaction: a copy that fails leaves no half map behind. Rows are read in key ranges of bounded size,
so a large map never sits in memory whole. Sequences are moved past the copied ids.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import duckdb
import numpy as np
import sqlalchemy as sa
from sqlalchemy.engine import Connection

from .. import __version__, utility
from ..config import MapSettings
from ..errors import MapDamagedError, VprdbError
from . import engine as eng
from . import migrate
from .blobs import stack_blobs, to_blob
from .schema import (
    MAP_TABLES,
    index_model,
    keypoints,
    map_meta,
    place_clusters,
    place_codes,
    place_id_seq,
    place_ranks,
    places,
    traverse_id_seq,
)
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
    (place_ranks, place_ranks.c.place_id),
    (index_model, index_model.c.id),
    (place_codes, place_codes.c.place_id),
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


def copy_map(
    src: str | Path, dst: str | Path, progress: Progress | None = None
) -> CopyReport | SalvageReport:
    """Copy the map at `src` to `dst` (a new DuckDB path, or an empty database); returns what it copied.

    A source that turns out damaged is copied as far as it reads (`salvage_map`): a SalvageReport.
    """
    try:
        return _copy_whole(src, dst, progress)
    except MapDamagedError as e:
        if e.name != eng.resolve(src)[0]:
            raise
        return salvage_map(src, dst, e.reason)


def _copy_whole(src: str | Path, dst: str | Path, progress: Progress | None) -> CopyReport:
    src_name, src_url = eng.resolve(src)
    dst_name, dst_url = eng.resolve(dst)
    if src_url == dst_url:
        raise VprdbError(f"{src_name}: source and destination are the same map")
    from .mapstore import MapStore  # the checks of an ordinary open: a map, at this vprdb's revision

    with MapStore.open(src, readonly=True) as store:
        k = store.settings.num_clusters
    start = time.perf_counter()
    src_engine = eng.make_engine(src_url, readonly=True)
    try:
        with (
            eng.database_errors(src_name),
            eng.connect(src_engine, src_name, readonly=True) as src_conn,
            src_conn.begin(),
        ):
            eng.read_one_snapshot(src_conn)  # every table as one moment left it, whoever writes meanwhile
            misfits = _misfits(src_conn, k)
            if misfits:
                raise MapDamagedError(src_name, misfits)
            revision = migrate.current_revision(src_conn)
            rows = _into_new(dst_name, dst_url, lambda conn: _copy_all(src_conn, conn, progress, src_name))
    finally:
        src_engine.dispose()
    return CopyReport(src_name, dst_name, revision, rows, time.perf_counter() - start)


# Rows a writer never leaves: arrays whose byte lengths do not fit their counts, places not whole.
_MISFITS = {
    "places whose arrays do not have their sizes": """
        SELECT count(*) FROM places p WHERE octet_length(p.assignment) <> 2 * p.assign_h * p.assign_w
        OR octet_length(p.vlad) <> {k} * (SELECT octet_length(c.residual) FROM place_clusters c
                                          WHERE c.place_id = p.id AND c.cluster = 0)""",
    "cluster rows whose residuals differ in size": """
        SELECT count(DISTINCT octet_length(residual)) - 1 FROM place_clusters""",
    "places without {k} cluster rows": """
        SELECT count(*) FROM places p
        WHERE (SELECT count(*) FROM place_clusters c WHERE c.place_id = p.id) <> {k}""",
    "keypoint rows whose arrays do not fit their count": """
        SELECT count(*) FROM keypoints WHERE octet_length(xy) <> 8 * count
        OR octet_length(descriptors) <> 2 * count * dim OR octet_length(scores) <> 2 * count""",
    "places whose keypoint rows do not add up": """
        SELECT count(*) FROM places p
        WHERE p.num_keypoints <> (SELECT coalesce(sum(count), 0) FROM keypoints q WHERE q.place_id = p.id)""",
}


def _misfits(conn: Connection, k: int) -> str:
    """What of the map's rows does not fit (a copy would carry it on), or ''."""
    found = []
    for what, query in _MISFITS.items():
        n = conn.execute(sa.text(query.format(k=k))).scalar() or 0
        if n > 0:
            found.append(f"{n} {what.format(k=k)}")
    return ", ".join(found)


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


# --------------------------------------------------------------------------------------------- salvage


@dataclass
class SalvageReport:
    """What a copy of a damaged map kept: the places that read whole, their utility recomputed."""

    source: str
    destination: str
    damage: str
    places_kept: int = 0
    places_left_out: int = 0
    seconds: float = 0.0


def salvage_map(src: str | Path, dst: str | Path, damage: str) -> SalvageReport:
    """Copy what can be read of a damaged map into a new one: every place whose rows read and fit.

        The settings, the vocabulary and the traverses must read (without them no place means anything).
        Places are read a chunk at a time; a chunk that fails is split until the places that fail are
        alone, and those are left out. Leaving places out changes the others' utility, so it is recomputed
        exactly over the places kept (the copy follows the exact engine and passes `vprdb utility --check`;
        the reservoir ranks are given again when it moves to the sampled estimator, and a large map's global
    index is stored again by its next ingest or `vprdb index`).
    """
    src_name, src_url = eng.resolve(src)
    dst_name, dst_url = eng.resolve(dst)
    if src_url == dst_url:
        raise VprdbError(f"{src_name}: source and destination are the same map")
    start = time.perf_counter()
    engine = eng.make_engine(src_url, readonly=True)
    try:
        try:
            conn = eng.connect(engine, src_name, readonly=True)
        except MapDamagedError:
            raise _lost(src_name, "the file", damage) from None
        with conn:
            meta, settings = _salvaged_meta(src_name, conn, damage)
            traverse_rows = _needed(src_name, conn, sa.select(traverses_table), "its traverses", damage)
            ids = [r["id"] for r in _needed(src_name, conn, sa.select(places.c.id), "its place ids", damage)]
            known = {r["id"] for r in traverse_rows}
            kept = [p for p in _whole_places(conn, sorted(ids), settings, 64) if p[0]["traverse_id"] in known]
    finally:
        engine.dispose()
    if ids and not kept:
        raise VprdbError(
            f"{src_name} is damaged: {damage}; none of its {len(ids)} places reads whole, so nothing was "
            "copied (restore from a copy)"
        )
    place_rows = [p for p, _, _ in kept]
    cluster_rows = [c for _, cs, _ in kept for c in cs]
    keypoint_rows = [k for _, _, ks in kept for k in ks]
    meta["es_sum"], meta["es_places"] = _recomputed(settings, place_rows, cluster_rows)
    if meta.get("utility_engine") == "sampled":  # the sums were recomputed exactly
        history = json.loads(meta.get("utility_history") or "[]")
        history.append({"engine": "exact", "places": len(place_rows), "reason": "salvaged copy"})
        meta.update(utility_engine="exact", utility_moments=None, negative_pairs=None)
        meta["utility_history"] = json.dumps(history, sort_keys=True)

    def fill(conn: Connection) -> dict[str, int]:
        for table, rows in (
            (map_meta, [meta]),
            (traverses_table, traverse_rows),
            (places, place_rows),
            (place_clusters, cluster_rows),
            (keypoints, keypoint_rows),
        ):
            for i in range(0, len(rows), 256):
                insert_rows(conn, table, rows[i : i + 256])
        for seq, column in _SEQUENCES:
            last = conn.execute(sa.select(sa.func.coalesce(sa.func.max(column), 0))).scalar_one()
            _advance(conn, seq, last)
        return {}

    _into_new(dst_name, dst_url, fill)
    return SalvageReport(
        src_name, dst_name, damage, len(place_rows), len(ids) - len(place_rows), time.perf_counter() - start
    )


def _lost(name: str, what: str, damage: str) -> VprdbError:
    return VprdbError(
        f"{name} is damaged: {damage}; {what} cannot be read, so nothing of it can be copied "
        "(restore from a copy)"
    )


def _needed(name: str, conn: Connection, stmt: sa.Select, what: str, damage: str) -> list[dict]:
    try:
        with conn.begin():
            return [dict(r._mapping) for r in conn.execute(stmt)]
    except (sa.exc.DBAPIError, duckdb.Error):
        raise _lost(name, what, damage) from None


def _salvaged_meta(name: str, conn: Connection, damage: str) -> tuple[dict, MapSettings]:
    """The map record with its settings and vocabulary checked; what else of it fails to read goes."""
    rows = _needed(name, conn, sa.select(map_meta).where(map_meta.c.id == 1), "its map record", damage)
    if not rows:
        raise _lost(name, "its map record", damage)
    row = rows[0]
    try:
        settings = MapSettings.from_json(row["settings"])
    except (ValueError, TypeError, AttributeError, VprdbError):
        raise _lost(name, "its settings", damage) from None
    k, vocabulary, dim = settings.num_clusters, row["vocabulary"], row["vocab_dim"]
    if vocabulary is not None and (not dim or len(vocabulary) != 4 * k * dim):
        raise _lost(name, "its vocabulary", damage)
    try:
        json.loads(row["model_versions"])
    except (TypeError, ValueError):
        row["model_versions"] = json.dumps({"vprdb": __version__})
    return row, settings


def _whole_places(conn: Connection, ids: list[int], settings: MapSettings, chunk: int) -> Iterator[tuple]:
    """(place row, its K cluster rows, its keypoint rows) of every place that reads and fits."""
    for i in range(0, len(ids), chunk):
        part = ids[i : i + chunk]
        try:
            with conn.begin():
                rows = _place_rows(conn, part)
        except (sa.exc.DBAPIError, duckdb.Error):
            if len(part) > 1:
                yield from _whole_places(conn, part, settings, max(1, len(part) // 2))
            continue
        for pid in part:
            found = rows.get(pid)
            if found is not None and _fits(*found, settings.num_clusters):
                yield found


def _place_rows(conn: Connection, ids: list[int]) -> dict[int, tuple]:
    found = conn.execute(sa.select(places).where(places.c.id.in_(ids)))
    got = {int(row["id"]): (dict(row), [], []) for row in found.mappings()}
    for table, index in ((place_clusters, 1), (keypoints, 2)):
        stmt = sa.select(table).where(table.c.place_id.in_(ids))
        for row in conn.execute(stmt.order_by(*[c.asc() for c in table.primary_key.columns])).mappings():
            if int(row["place_id"]) in got:
                got[int(row["place_id"])][index].append(dict(row))
    return got


def _fits(place: dict, clusters: list[dict], kps: list[dict], k: int) -> bool:
    """Whether a place's rows are what a writer stores: K cluster rows, arrays of their shapes."""
    try:
        if sorted(c["cluster"] for c in clusters) != list(range(k)) or not place["image"]:
            return False
        dim = len(clusters[0]["residual"]) // 4
        if any(len(c["residual"]) != 4 * dim for c in clusters) or len(place["vlad"]) != 4 * k * dim:
            return False
        if len(place["assignment"]) != 2 * place["assign_h"] * place["assign_w"]:
            return False
        per_cluster = {c["cluster"]: c["num_keypoints"] for c in clusters}
        for q in kps:
            n, d = q["count"], q["dim"]
            if len(q["xy"]) != 8 * n or len(q["descriptors"]) != 2 * n * d or len(q["scores"]) != 2 * n:
                return False
            if per_cluster.get(q["cluster"]) != n:
                return False
        return sum(per_cluster.values()) == place["num_keypoints"] == sum(q["count"] for q in kps)
    except (TypeError, KeyError, IndexError):
        return False


def _recomputed(settings: MapSettings, place_rows: list[dict], cluster_rows: list[dict]) -> tuple[bytes, int]:
    """The kept places' utility from scratch, written into their rows; the ES sums and their count."""
    k, n = settings.num_clusters, len(place_rows)
    if not n:
        return to_blob(np.zeros(k), "f8"), 0
    vlad = stack_blobs([p["vlad"] for p in place_rows], "f4", (n, -1))
    residuals = stack_blobs([c["residual"] for c in cluster_rows], "f4", (n, k, -1))
    presence = np.array([c["present"] for c in cluster_rows], bool).reshape(n, k)
    positions = np.array([[_coord(p["x"]), _coord(p["y"])] for p in place_rows], np.float64)
    slices = utility.distance_slices(vlad, residuals, settings.utility_distance)
    state = utility.batch_utility(slices, presence, positions, settings.positive_radius)
    for i, p in enumerate(place_rows):
        p["neg_count"] = int(state.neg_count[i])
    for j, c in enumerate(cluster_rows):
        c["ps_sum"] = float(state.ps_sum[j // k, j % k])
    return to_blob(state.es_sum, "f8"), n


def _coord(value) -> float:
    return np.nan if value is None else float(value)
