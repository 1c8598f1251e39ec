"""Queries shared by `MapStore` (short read transactions) and `MapWriter` (inside its transaction)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence

import numpy as np
import sqlalchemy as sa
from sqlalchemy.engine import Connection

from ..errors import VprdbError
from ..types import LocalFeatures
from .blobs import from_blob, stack_blobs, to_blob
from .compressed_index import IndexModel
from .records import PlaceIndex, UtilityRows
from .schema import KEY_STRIDE, index_model, keypoints, place_clusters, place_codes, place_ranks, places

# DuckDB answers `key IN (...)` from the key's index for at most 2048 rows (its index_scan_max_count;
# or 0.1% of the table's rows if more), else it scans the whole table, keypoint blobs included: 2560
# keys of a 100k-place map took 1.5 s and a 1.9 GB process peak, in pieces of 2048 0.19 s and 0.22 GB.
INDEX_KEYS = 2048
# Places whose cluster rows one read fetches: reading a 1M-place map's 16M rows at once held them several
# times over (the database's result, numpy's columns, the ownership check's sort).
CLUSTER_READ_PLACES = 50_000


def columns(conn: Connection, stmt: sa.Select, fixed: Sequence[str] | None = None) -> list[Sequence]:
    """The result of `stmt` column by column, for big reads.

    DuckDB: straight from the raw connection into numpy (no per-row Python objects; NULLs become NaN in
    float columns); `stmt` must only bind plain numbers, rendered literally. `fixed`: the columns'
    numpy dtypes ("i8", "i4", "i2", "f8", "?") when every one is fixed-width and never NULL, which
    PostgreSQL then sends in binary straight into a numpy record array (`_binary_columns`). Elsewhere:
    rows, transposed.
    """
    width = len(stmt.selected_columns)
    if conn.dialect.name == "postgresql" and fixed is not None:
        return _binary_columns(conn, stmt, fixed)
    if conn.dialect.name != "duckdb":
        rows = conn.execute(stmt).all()
        return list(zip(*rows, strict=True)) if rows else [()] * width
    sql = str(stmt.compile(dialect=conn.dialect, compile_kwargs={"literal_binds": True}))
    out = list(conn.connection.dbapi_connection.execute(sql).fetchnumpy().values())
    return [c.filled(np.nan) if isinstance(c, np.ma.MaskedArray) else c for c in out]


def _binary_columns(conn: Connection, stmt: sa.Select, dtypes: Sequence[str]) -> list[np.ndarray]:
    """`columns` of fixed-width, non-NULL columns on PostgreSQL, in the connection's transaction:
    fetched in binary and made one numpy record array. Through SQLAlchemy's rows and a transpose, the
    1.6M cluster rows of a 100k-place map took 6 s of a 9 s read; a binary COPY parsed by numpy came
    out slower than this (psycopg hands a COPY over one row at a time)."""
    sql = str(stmt.compile(dialect=conn.dialect, compile_kwargs={"literal_binds": True}))
    with conn.connection.dbapi_connection.cursor(binary=True) as cur:
        cur.execute(sql)
        rows = cur.fetchall()
    table = np.array(rows, dtype=[(f"c{i}", d) for i, d in enumerate(dtypes)])
    return [table[f"c{i}"] for i in range(len(dtypes))]


def place_index(conn: Connection, after_id: int = 0) -> PlaceIndex:
    """Ids, positions, reservoir ranks and estimate sizes of every place with id > after_id (one
    narrow query)."""
    rank = sa.func.coalesce(place_ranks.c.rank, 0)  # every place has one once the map is sampled
    at = sa.func.coalesce(place_ranks.c.estimated_at, 0)
    stmt = (
        sa.select(places.c.id, places.c.x, places.c.y, rank, at)
        .outerjoin(place_ranks, place_ranks.c.place_id == places.c.id)
        .where(places.c.id > int(after_id))
    )
    ids, xs, ys, ranks, at = columns(conn, stmt.order_by(places.c.id))
    n = len(ids)
    return PlaceIndex(
        np.asarray(ids, np.int64),
        np.array([xs, ys], np.float64).T.reshape(n, 2),
        np.asarray(ranks, np.int64),
        np.asarray(at, np.int64),
    )


def slices_of(
    conn: Connection, num_clusters: int, place_ids: Sequence[int], kind: str
) -> tuple[np.ndarray, np.ndarray]:
    """(ids in id order, (n, K, D) float64 distance slices) of the named places.

    "official" slices are the stored VLAD vectors, read by the places' key; "raw" ones are the
    residuals, whose cluster rows (a composite key) DuckDB finds only by scanning.
    """
    chosen = sorted({int(i) for i in place_ids})
    if kind == "official":
        stmt = sa.select(places.c.id, places.c.vlad).where(places.c.id.in_(chosen)).order_by(places.c.id)
        ids, vlads = columns(conn, stmt) if chosen else ([], [])
        n = len(ids)
        dim = len(vlads[0]) // 4 // num_clusters if n else 0
        return np.asarray(ids, np.int64), stack_blobs(vlads, "f4", (n, num_clusters, dim)).astype(np.float64)
    rows = utility_rows(conn, num_clusters, ids=chosen)
    return rows.place_ids, rows.residuals.astype(np.float64)


def reservoir_members(
    conn: Connection, num_clusters: int, size: int, kind: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids in id order, their reservoir ranks, (n, K, D) distance slices) of the `size` places first in
    reservoir order (rank, then id)."""
    order = place_ranks.c.rank, place_ranks.c.place_id
    stmt = sa.select(place_ranks.c.place_id, place_ranks.c.rank).order_by(*order).limit(int(size))
    rank_of = {int(i): int(r) for i, r in conn.execute(stmt)}
    ids, slices = slices_of(conn, num_clusters, list(rank_of), kind)
    return ids, np.array([rank_of[int(i)] for i in ids], np.int64), slices


def unranked_places(conn: Connection) -> tuple[np.ndarray, list[str]]:
    """(ids, sha256) of the places without a reservoir rank."""
    stmt = (
        sa.select(places.c.id, places.c.sha256)
        .outerjoin(place_ranks, place_ranks.c.place_id == places.c.id)
        .where(place_ranks.c.rank.is_(None))
    )
    rows = conn.execute(stmt).all()
    return np.array([r[0] for r in rows], np.int64), [r[1] for r in rows]


def utility_rows(
    conn: Connection,
    num_clusters: int,
    after_id: int = 0,
    slices: bool = True,
    ids: Sequence[int] | None = None,
    slice_kind: str | None = None,
) -> UtilityRows:
    """Every place with id > after_id (or the places `ids` names): one query over places, then their
    cluster rows CLUSTER_READ_PLACES places at a time, each piece placed in the result as it arrives.

    `slices=False` leaves out the VLAD vectors and residuals (empty (N, 0) and (N, K, 0) arrays): the
    14 kB a place that only the utility update reads, not the query's view of the utility or the
    evaluation. `slice_kind` reads only what distance slices of that kind are cut from: "official"
    the VLAD vectors (the residuals left out), "raw" the residuals (the VLAD vectors left out).
    """
    k = num_clusters
    with_vlad = slices and slice_kind != "raw"
    with_residuals = slices and slice_kind != "official"
    place_cols = [places.c[c] for c in ("id", "traverse_id", "seq_index", "x", "y", "neg_count")]
    if with_vlad:
        place_cols.append(places.c.vlad)
    which = places.c.id > int(after_id) if ids is None else places.c.id.in_(sorted({int(i) for i in ids}))
    place_ids, tids, seqs, xs, ys, negs, *vlads = columns(
        conn, sa.select(*place_cols).where(which).order_by(places.c.id)
    )
    place_ids = np.asarray(place_ids, np.int64)
    n = len(place_ids)
    presence = np.zeros((n, k), bool)
    ps_sum = np.zeros((n, k), np.float64)
    residuals = None
    chunk = CLUSTER_READ_PLACES
    for lo in range(0, n, chunk):
        part = place_ids[lo : lo + chunk]
        present, ps, blobs = _cluster_rows(conn, k, part, with_residuals, every_between=ids is None)
        presence[lo : lo + len(part)] = present
        ps_sum[lo : lo + len(part)] = ps
        if with_residuals:
            if residuals is None:  # every residual has the first one's size, or the read fails
                residuals = np.empty((n, k, len(blobs[0]) // 4), np.float32)
            residuals[lo : lo + len(part)] = stack_blobs(blobs, "f4", (len(part), *residuals.shape[1:]))
    dim = len(vlads[0][0]) // 4 // k if n and with_vlad else 0
    return UtilityRows(
        place_ids=place_ids,
        traverse_ids=np.asarray(tids, np.int64),
        seq_index=np.asarray(seqs, np.int64),
        positions=np.array([xs, ys], np.float64).T.reshape(n, 2),  # None becomes NaN
        presence=presence,
        vlad=stack_blobs(vlads[0], "f4", (n, k * dim)) if with_vlad else np.zeros((n, 0), np.float32),
        residuals=residuals if residuals is not None else np.zeros((n, k, 0), np.float32),
        ps_sum=ps_sum,
        neg_count=np.asarray(negs, np.int64),
    )


def _cluster_rows(
    conn: Connection, k: int, place_ids: np.ndarray, with_residuals: bool, every_between: bool
) -> tuple[np.ndarray, np.ndarray, Sequence[bytes]]:
    """((n, K) presence, (n, K) PS sums, n * K residual blobs or ()) of places given in id order;
    `every_between`: they are all the map's places from the first to the last (read as a range)."""
    owner, cluster = place_clusters.c.place_id, place_clusters.c.cluster
    cols = [owner, cluster, place_clusters.c.present, place_clusters.c.ps_sum]
    if with_residuals:
        cols.append(place_clusters.c.residual)
    if every_between:
        span = owner.between(int(place_ids[0]), int(place_ids[-1]))
    else:
        span = owner.in_([int(i) for i in place_ids])
    stmt = sa.select(*cols).where(span)
    in_order = conn.dialect.name == "duckdb"
    if in_order:  # PostgreSQL's sort of a piece's 800k rows spilled to disk: numpy orders them there
        stmt = stmt.order_by(owner, cluster)
    fixed = None if with_residuals else ("i8", "i2", "?", "f8")
    owners, clusters, present, ps, *blobs = columns(conn, stmt, fixed=fixed)
    owners = np.asarray(owners, np.int64)
    order = np.arange(len(owners)) if in_order else np.lexsort((np.asarray(clusters, np.int64), owners))
    # The place rows and these are two snapshots where the database reads committed data (PostgreSQL):
    # a place another writer commits between them has cluster rows but no place row, and is left out;
    # so is a place between two of those asked for.
    order = order[np.isin(owners[order], place_ids)]
    present, ps = np.asarray(present)[order], np.asarray(ps)[order]
    blobs = [[blobs[0][i] for i in order]] if blobs else []
    n = len(place_ids)
    if len(present) != n * k:
        raise VprdbError(f"the map holds {len(present)} cluster rows for {n} places of {k} clusters")
    shape = (n, k)
    return (
        np.asarray(present, bool).reshape(shape),
        np.asarray(ps, np.float64).reshape(shape),
        (blobs[0] if blobs else ()),
    )


def keypoints_of(
    conn: Connection, num_clusters: int, place_ids: Sequence[int], kept: Mapping[int, np.ndarray] | None
) -> dict[int, tuple[LocalFeatures, np.ndarray]]:
    """Keypoints of the places, only of their kept clusters, in one query; grouped by cluster."""
    ids = [int(i) for i in place_ids]
    if not ids:
        return {}
    cols = (
        keypoints.c.place_id,
        keypoints.c.cluster,
        keypoints.c.count,
        keypoints.c.dim,
        keypoints.c.xy,
        keypoints.c.descriptors,
        keypoints.c.scores,
    )
    every = np.arange(num_clusters)
    keys = [
        i * KEY_STRIDE + int(c)
        for i in ids
        for c in (every if kept is None else np.flatnonzero(np.asarray(kept[i], bool)))
    ]
    rows = []
    keys.sort()  # the pieces then come in key order: each place's rows in cluster order
    for start in range(0, len(keys), INDEX_KEYS):
        piece = keys[start : start + INDEX_KEYS]
        rows += conn.execute(
            sa.select(*cols).where(keypoints.c.key.in_(piece)).order_by(keypoints.c.key)
        ).all()
    grouped: dict[int, list] = {i: [] for i in ids}
    for row in rows:
        grouped[int(row[0])].append(row)
    # a place with nothing kept still gets descriptors of the right width, (0, dim)
    dim = rows[0][3] if rows else conn.execute(sa.select(keypoints.c.dim).limit(1)).scalar() or 0
    return {i: _features(grouped[i], dim) for i in ids}


def _features(rows: list, dim: int) -> tuple[LocalFeatures, np.ndarray]:
    """(place_id, cluster, count, dim, xy, descriptors, scores) rows of one place -> its features."""
    if not rows:
        none = np.zeros(0, np.float32)
        return LocalFeatures(none.reshape(0, 2), none.reshape(0, dim), none), np.zeros(0, np.int16)
    xy = stack_blobs([r[4] for r in rows], "f4", (-1, 2))
    desc = stack_blobs([r[5] for r in rows], "f2", (-1, dim)).astype(np.float32)
    scores = stack_blobs([r[6] for r in rows], "f2", (-1,)).astype(np.float32)
    clusters = np.repeat(np.array([r[1] for r in rows], np.int16), [r[2] for r in rows])
    return LocalFeatures(xy, desc, scores), clusters


def stored_index_model(conn: Connection) -> tuple[IndexModel, int] | None:
    """The map's stored compressed-index model and the map size it was fitted at; None without one."""
    row = conn.execute(
        sa.select(
            index_model.c.conf,
            index_model.c.fitted_places,
            index_model.c.mean,
            index_model.c.components,
            index_model.c.centroids,
        )
    ).one_or_none()
    if row is None:
        return None
    record = json.loads(row.conf)
    dim, shape = int(record["input_dim"]), record["centroids"]
    model = IndexModel(
        record["settings"],
        from_blob(row.mean, "f4", (dim,)),
        from_blob(row.components, "f4", (-1, dim)),
        from_blob(row.centroids, "f4", (int(shape[0]), int(shape[1]))),
    )
    return model, int(row.fitted_places)


def index_model_row(model: IndexModel, fitted_places: int) -> dict:
    """The stored form of a model (`stored_index_model` reads it back)."""
    record = {
        "settings": model.conf,
        "input_dim": int(model.mean.shape[0]),
        "centroids": [int(n) for n in model.centroids.shape],
    }
    return {
        "id": 1,
        "conf": json.dumps(record, sort_keys=True),
        "fitted_places": int(fitted_places),
        "mean": to_blob(model.mean, "f4"),
        "components": to_blob(model.components, "f4"),
        "centroids": to_blob(model.centroids, "f4"),
    }


def codes_in(conn: Connection, lo: int, hi: int, dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(place ids, lists, (n, dim) float32 codes) of the places lo <= id <= hi that have a code."""
    stmt = (
        sa.select(place_codes.c.place_id, place_codes.c.list, place_codes.c.code)
        .where(place_codes.c.place_id.between(int(lo), int(hi)))
        .order_by(place_codes.c.place_id)
    )
    ids, lists, codes = columns(conn, stmt)
    if not len(ids):
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, dim), np.float32)
    vectors = stack_blobs(list(codes), "f4", (len(ids), dim))
    return np.asarray(ids, np.int64), np.asarray(lists, np.int64), vectors
