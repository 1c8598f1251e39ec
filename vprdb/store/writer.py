"""`MapWriter`: every write to a map, inside one transaction that holds the map's write lock.

Bulk paths are set-based: rows go in with one statement per table, and utility increments are staged
and applied with one UPDATE ... FROM per table. On DuckDB both read numpy arrays registered on the raw
connection; other backends use a multi-row INSERT and stage deltas through a temporary table.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from itertools import count

import duckdb
import numpy as np
import sqlalchemy as sa
from sqlalchemy.engine import Connection

from ..config import MapSettings
from ..errors import VprdbError
from ..types import LocalFeatures
from .blobs import from_blob, to_blob
from .compressed_index import CompressedIndex, IndexModel
from .engine import utf8
from .reads import (
    index_model_row,
    keypoints_of,
    place_index,
    slices_of,
    stored_index_model,
    unranked_places,
    utility_rows,
)
from .records import PlaceIndex, PlaceRecord, UtilityRows
from .schema import (
    KEY_STRIDE,
    index_model,
    keypoints,
    map_meta,
    place_clusters,
    place_codes,
    place_id_seq,
    place_ranks,
    places,
    traverses,
    utc_now,
)

_stage_names = count()


class MapWriter:
    def __init__(self, conn: Connection, settings: MapSettings) -> None:
        self._conn = conn
        self._k = settings.num_clusters
        self._index: CompressedIndex | None | bool = False  # False: the stored model not read yet

    # ------------------------------------------------------------------------------ map metadata
    def vocabulary(self) -> np.ndarray | None:
        """The stored vocabulary as this transaction sees it (another writer may have fitted it first)."""
        blob, dim = self._conn.execute(sa.select(map_meta.c.vocabulary, map_meta.c.vocab_dim)).one()
        return None if blob is None else from_blob(blob, "f4", (self._k, dim))

    def set_vocabulary(self, centroids: np.ndarray) -> None:
        centroids = np.asarray(centroids, np.float32)
        if centroids.ndim != 2 or centroids.shape[0] != self._k:
            raise VprdbError(f"vocabulary must be ({self._k}, D) centroids, got shape {centroids.shape}")
        self._meta(vocabulary=to_blob(centroids, "f4"), vocab_dim=int(centroids.shape[1]))

    def geo_origin(self) -> tuple[float, float] | None:
        """The origin of the map's local metric frame as this transaction sees it (None: not set)."""
        lat, lon = self._conn.execute(sa.select(map_meta.c.geo_lat, map_meta.c.geo_lon)).one()
        return None if lat is None else (float(lat), float(lon))

    def set_geo_origin(self, lat: float, lon: float) -> None:
        self._meta(geo_lat=float(lat), geo_lon=float(lon))

    def set_model_versions(self, versions: Mapping[str, str]) -> None:
        """Merge `versions` (model name -> version or weights digest) into the map's record."""
        old = json.loads(self._conn.execute(sa.select(map_meta.c.model_versions)).scalar_one())
        self._meta(model_versions=json.dumps({**old, **versions}, sort_keys=True))

    def set_calibration(self, record: Mapping[str, float | str] | None) -> None:
        """Store the scoring's calibration (a small JSON record; None forgets it)."""
        self._meta(calibration=None if record is None else json.dumps(dict(record), sort_keys=True))

    def es_state(self) -> tuple[np.ndarray, int]:
        blob, n = self._conn.execute(sa.select(map_meta.c.es_sum, map_meta.c.es_places)).one()
        return from_blob(blob, "f8"), int(n)

    def set_es(self, es_sum: np.ndarray, n_places: int) -> None:
        es_sum = np.asarray(es_sum, np.float64)
        if es_sum.shape != (self._k,):
            raise VprdbError(f"ES sums must be ({self._k},), got shape {es_sum.shape}")
        self._meta(es_sum=to_blob(es_sum, "f8"), es_places=int(n_places))

    def utility_engine(self) -> str:
        """The engine the stored sums follow, as this transaction sees it."""
        return self._conn.execute(sa.select(map_meta.c.utility_engine)).scalar_one() or "exact"

    def set_utility_engine(self, engine: str, record: Mapping[str, object]) -> None:
        """Move the map to `engine`, appending `record` (places, reason, ...) to its history."""
        old = self._conn.execute(sa.select(map_meta.c.utility_history)).scalar_one()
        history = [*json.loads(old or "[]"), {**record, "engine": engine, "at": utc_now().isoformat()}]
        self._meta(utility_engine=engine, utility_history=json.dumps(history, sort_keys=True))

    def moments(self) -> tuple[np.ndarray | None, int]:
        """The sampled estimator's stored running sums (float64 vector) and ordered negative pairs."""
        blob, pairs = self._conn.execute(
            sa.select(map_meta.c.utility_moments, map_meta.c.negative_pairs)
        ).one()
        return (None if blob is None else from_blob(blob, "f8")), int(pairs or 0)

    def set_moments(self, values: np.ndarray | None, negative_pairs: int | None) -> None:
        self._meta(
            utility_moments=None if values is None else to_blob(np.asarray(values, np.float64), "f8"),
            negative_pairs=None if negative_pairs is None else int(negative_pairs),
        )

    def set_utility_samples(self, samples: int) -> MapSettings:
        """Change the estimator's reservoir size, the one setting a map may change after creation (its
        meaning is only the sampled estimator's, and moving to it recomputes every sum)."""
        text = self._conn.execute(sa.select(map_meta.c.settings)).scalar_one()
        settings = dataclasses.replace(MapSettings.from_json(text), utility_samples=samples)
        self._meta(settings=settings.to_json())
        return settings

    def _meta(self, **values) -> None:
        self._conn.execute(sa.update(map_meta).where(map_meta.c.id == 1).values(**values))

    # ---------------------------------------------------------------------------------- places
    def ensure_traverse(self, name: str, conditions: str = "") -> int:
        name, conditions = utf8(name), utf8(conditions)
        found = self._conn.execute(sa.select(traverses.c.id).where(traverses.c.name == name)).scalar()
        if found is not None:
            return int(found)
        return int(
            self._conn.execute(
                sa.insert(traverses)
                .values(name=name, conditions=conditions, created_at=utc_now())
                .returning(traverses.c.id)
            ).scalar_one()
        )

    def rows_after(self, last_place_id: int, slice_kind: str | None = None) -> UtilityRows:
        """Places committed (by any writer) after `last_place_id`, as this transaction sees them
        (`slice_kind`: only what that kind of distance slices needs, see `reads.utility_rows`)."""
        return utility_rows(self._conn, self._k, last_place_id, slice_kind=slice_kind)

    def place_index(self, after_id: int = 0) -> PlaceIndex:
        return place_index(self._conn, after_id)

    def rows_of(self, place_ids: Sequence[int]) -> UtilityRows:
        """The named places' utility rows (slices included), in id order."""
        return utility_rows(self._conn, self._k, ids=place_ids)

    def slices_of(self, place_ids: Sequence[int], kind: str) -> tuple[np.ndarray, np.ndarray]:
        """(ids in id order, (n, K, D) distance slices of `kind`) of the named places."""
        return slices_of(self._conn, self._k, place_ids, kind)

    def unranked_places(self) -> tuple[np.ndarray, list[str]]:
        return unranked_places(self._conn)

    def set_sample_ranks(self, place_ids: np.ndarray, ranks: np.ndarray) -> None:
        """Give places their reservoir rank (places stored before ranks existed)."""
        rows = [{"place_id": int(i), "rank": int(r)} for i, r in zip(place_ids, ranks, strict=True)]
        insert_rows(self._conn, place_ranks, rows)

    def add_places(self, records: Sequence[PlaceRecord]) -> list[int]:
        """Store whole places (image, descriptions, cluster rows, keypoints by cluster); ids in order."""
        if not records:
            return []
        ids = self._allocate_ids(len(records))
        place_rows, cluster_rows, keypoint_rows = [], [], []
        for pid, rec in zip(ids, records, strict=True):
            place_row, clusters, kps = _rows(pid, rec, self._k)
            place_rows.append(place_row)
            cluster_rows += clusters
            keypoint_rows += kps
        try:
            insert_rows(self._conn, places, place_rows)
            insert_rows(self._conn, place_clusters, cluster_rows)
            if keypoint_rows:
                insert_rows(self._conn, keypoints, keypoint_rows)
            ranks = [
                {"place_id": pid, "rank": int(rec.sample_rank), "estimated_at": rec.estimated_at}
                for pid, rec in zip(ids, records, strict=True)
                if rec.sample_rank is not None
            ]
            insert_rows(self._conn, place_ranks, ranks)
            index = self._stored_index()
            if index is not None:
                self.add_codes(index, np.array(ids), np.stack([rec.description.vlad for rec in records]))
        except (sa.exc.IntegrityError, duckdb.ConstraintException) as e:
            reason = str(getattr(e, "orig", None) or e).splitlines()[0]
            raise VprdbError(
                f"cannot store this batch of places (a place of a traverse is stored once, "
                f"by sha256): {reason}"
            ) from None
        return ids

    # ------------------------------------------------------------------- the stored global index
    def _stored_index(self) -> CompressedIndex | None:
        """An empty index of the map's stored model (None without one), read once a transaction."""
        if self._index is False:
            stored = stored_index_model(self._conn)
            self._index = None if stored is None else CompressedIndex.from_model(stored[0])
        return self._index

    def set_index_model(self, model: IndexModel, fitted_places: int) -> None:
        """Store a compressed-index model, replacing any earlier one and every code made by it."""
        self._conn.execute(sa.delete(place_codes))
        self._conn.execute(sa.delete(index_model))
        row = {**index_model_row(model, fitted_places), "created_at": utc_now()}
        insert_rows(self._conn, index_model, [row])
        self._index = CompressedIndex.from_model(model)

    def add_codes(self, index: CompressedIndex, place_ids: np.ndarray, vlads: np.ndarray) -> None:
        """Store the codes of places (their VLADs encoded by `index`, the stored model's)."""
        lists, reduced = index.encode(vlads)
        rows = [
            {"place_id": int(pid), "list": int(lst), "code": to_blob(code, "f4")}
            for pid, lst, code in zip(place_ids, lists, reduced, strict=True)
        ]
        insert_rows(self._conn, place_codes, rows)

    def _allocate_ids(self, n: int) -> list[int]:
        stmt = sa.select(place_id_seq.next_value()).select_from(sa.func.generate_series(1, n))
        return sorted(int(i) for i in self._conn.execute(stmt).scalars())

    # --------------------------------------------------------------------------------- utility
    def add_utility(self, place_ids: np.ndarray, ps_delta: np.ndarray, neg_delta: np.ndarray) -> None:
        """ps_sum[place, K] += ps_delta and neg_count[place] += neg_delta, set-based."""
        place_ids = np.asarray(place_ids, np.int64)
        ps_delta = np.asarray(ps_delta, np.float64)
        neg_delta = np.asarray(neg_delta, np.int64)
        t = place_ids.shape[0]
        if ps_delta.shape != (t, self._k) or neg_delta.shape != (t,):
            raise VprdbError(
                f"utility deltas must be ({t}, {self._k}) and ({t},), "
                f"got {ps_delta.shape} and {neg_delta.shape}"
            )
        if np.unique(place_ids).size != t:
            raise VprdbError("utility deltas must name each place once")
        rows, cols = np.nonzero(ps_delta)
        ps_stage = {
            "place_id": place_ids[rows],
            "cluster": cols.astype(np.int16),
            "delta": ps_delta[rows, cols],
        }
        nz = np.flatnonzero(neg_delta)
        neg_stage = {"id": place_ids[nz], "delta": neg_delta[nz]}
        if rows.size:
            apply_deltas(self._conn, place_clusters, "ps_sum", ps_stage)
        if nz.size:
            apply_deltas(self._conn, places, "neg_count", neg_stage)

    def set_estimates(
        self, place_ids: np.ndarray, ps_sum: np.ndarray, neg_count: np.ndarray, estimated_at: np.ndarray
    ) -> None:
        """The sampled estimator re-estimated these places, each at a map size `estimated_at` (T,):
        their ps_sum (T, K) and neg_count (T,) replace the stored ones, set-based."""
        place_ids = np.asarray(place_ids, np.int64)
        ps_sum = np.asarray(ps_sum, np.float64)
        neg_count = np.asarray(neg_count, np.int64)
        estimated_at = np.asarray(estimated_at, np.int64)
        t = place_ids.shape[0]
        shapes = (ps_sum.shape, neg_count.shape, estimated_at.shape)
        if shapes != ((t, self._k), (t,), (t,)) or np.unique(place_ids).size != t:
            raise VprdbError(f"estimates must name {t} places once, with ({t}, {self._k}) PS sums")
        if not t:
            return
        ps_stage = {
            "place_id": np.repeat(place_ids, self._k),
            "cluster": np.tile(np.arange(self._k, dtype=np.int16), t),
            "delta": ps_sum.ravel(),
        }
        apply_deltas(self._conn, place_clusters, "ps_sum", ps_stage, add=False)
        apply_deltas(self._conn, places, "neg_count", {"id": place_ids, "delta": neg_count}, add=False)
        stage = {"place_id": place_ids, "delta": estimated_at}
        apply_deltas(self._conn, place_ranks, "estimated_at", stage, add=False)

    def set_estimated_at(self, size: int | None) -> None:
        """Every place's estimate made at map size `size` (moving the map to the estimator), or none."""
        self._conn.execute(sa.update(place_ranks).values(estimated_at=None if size is None else int(size)))

    # ------------------------------------------------------------------------------- keypoints
    def drop_keypoints(self, place_ids: np.ndarray, dropped: np.ndarray) -> int:
        """Delete each place's keypoints of its `dropped` (T, K) clusters; the keypoint counts follow.

        Compaction's verb: the rows go for good. Clusters already without keypoints cost nothing, so a
        second call with the same arguments changes nothing. Returns how many keypoints were deleted.
        """
        place_ids = np.asarray(place_ids, np.int64)
        dropped = np.asarray(dropped, bool)
        if dropped.shape != (place_ids.shape[0], self._k):
            raise VprdbError(
                f"dropped clusters must be ({place_ids.shape[0]}, {self._k}), got shape {dropped.shape}"
            )
        rows, cols = np.nonzero(dropped)
        keys = [int(key) for key in place_ids[rows] * KEY_STRIDE + cols]
        if not keys:
            return 0
        found = self._conn.execute(
            sa.select(keypoints.c.key, keypoints.c.place_id, keypoints.c.cluster, keypoints.c.count).where(
                keypoints.c.key.in_(keys)
            )
        ).all()
        if not found:
            return 0
        self._conn.execute(sa.delete(keypoints).where(keypoints.c.key.in_([int(r[0]) for r in found])))
        owner = np.array([r[1] for r in found], np.int64)
        count = np.array([r[3] for r in found], np.int64)
        cluster_stage = {
            "place_id": owner,
            "cluster": np.array([r[2] for r in found], np.int16),
            "delta": -count,
        }
        apply_deltas(self._conn, place_clusters, "num_keypoints", cluster_stage)
        ids, which = np.unique(owner, return_inverse=True)
        place_delta = np.bincount(which, weights=count).astype(np.int64)
        apply_deltas(self._conn, places, "num_keypoints", {"id": ids, "delta": -place_delta})
        return int(count.sum())

    def keep_strongest_keypoints(self, place_ids: np.ndarray, kept: np.ndarray, limit: int) -> int:
        """Keep, of each place, at most `limit` keypoints: its strongest by detection score among those
        of its `kept` (T, K) clusters; the rest are deleted and the counts follow.

        Compaction's verb for a keypoint budget. A place already within it loses nothing, so a second
        call with the same arguments changes nothing. Returns how many keypoints were deleted.
        """
        place_ids = np.asarray(place_ids, np.int64)
        kept = np.asarray(kept, bool)
        if kept.shape != (place_ids.shape[0], self._k):
            raise VprdbError(
                f"kept clusters must be ({place_ids.shape[0]}, {self._k}), got shape {kept.shape}"
            )
        if limit < 1:
            raise VprdbError(f"a keypoint budget must be >= 1 (got {limit})")
        stored = keypoints_of(self._conn, self._k, [int(p) for p in place_ids], None)
        keys, rows, owners, cluster_ids, deltas, lost = [], [], [], [], [], []
        for pid, keep_clusters in zip(place_ids, kept, strict=True):
            if int(pid) not in stored:
                continue
            features, clusters = stored[int(pid)]
            candidates = np.flatnonzero(keep_clusters[clusters])
            # strongest first; ties keep the stored order, so a re-run picks the same ones
            strongest = candidates[np.argsort(-features.scores[candidates], kind="stable")[:limit]]
            if len(strongest) == len(features):
                continue
            keep = np.sort(strongest)
            before = np.bincount(clusters, minlength=self._k)
            after = np.bincount(clusters[keep], minlength=self._k)
            keys += [int(pid) * KEY_STRIDE + int(c) for c in np.flatnonzero(before)]
            rows += _keypoint_rows(int(pid), features.subset(keep), clusters[keep], after)
            changed = np.flatnonzero(before != after)
            owners.append(np.full(len(changed), int(pid), np.int64))
            cluster_ids.append(changed.astype(np.int16))
            deltas.append((after - before)[changed].astype(np.int64))
            lost.append((int(pid), len(features) - len(keep)))
        if not lost:
            return 0
        self._conn.execute(sa.delete(keypoints).where(keypoints.c.key.in_(keys)))
        insert_rows(self._conn, keypoints, rows)
        stage = {"place_id": np.concatenate(owners), "cluster": np.concatenate(cluster_ids)}
        apply_deltas(self._conn, place_clusters, "num_keypoints", {**stage, "delta": np.concatenate(deltas)})
        ids, counts = (np.array(v, np.int64) for v in zip(*lost, strict=True))
        apply_deltas(self._conn, places, "num_keypoints", {"id": ids, "delta": -counts})
        return int(counts.sum())


def _rows(pid: int, rec: PlaceRecord, k: int) -> tuple[dict, list[dict], list[dict]]:
    """The rows of one place: itself, its K cluster rows, and one keypoint row per non-empty cluster."""
    residuals, clusters, ps_sum = _checked(rec, k)
    d, f = rec.description, rec.features
    assignment = np.asarray(d.assignment, np.int16)
    place = {
        "id": pid,
        "traverse_id": rec.traverse_id,
        "seq_index": rec.seq_index,
        "image": rec.image_jpeg,
        "original_path": utf8(rec.original_path),
        "sha256": rec.sha256,
        "x": _opt(rec.x),
        "y": _opt(rec.y),
        "lat": _opt(rec.lat),
        "lon": _opt(rec.lon),
        "timestamp": _opt(rec.timestamp),
        "vlad": to_blob(d.vlad, "f4"),
        "assignment": to_blob(assignment, "i2"),
        "assign_h": int(assignment.shape[0]),
        "assign_w": int(assignment.shape[1]),
        "neg_count": int(rec.neg_count),
        "num_keypoints": len(f),
    }
    counts = np.bincount(clusters, minlength=k)
    presence = np.asarray(d.presence, bool)
    cluster_rows = [
        {
            "place_id": pid,
            "cluster": c,
            "present": bool(presence[c]),
            "residual": to_blob(residuals[c], "f4"),
            "ps_sum": float(ps_sum[c]),
            "num_keypoints": int(counts[c]),
        }
        for c in range(k)
    ]
    return place, cluster_rows, _keypoint_rows(pid, f, clusters, counts)


def _checked(rec: PlaceRecord, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A record's residuals (K, D) f32, keypoint clusters (N,) i64 and PS sums (K,) f64, shapes checked."""
    d, f = rec.description, rec.features
    where = f"place {rec.original_path!r}"
    residuals = np.asarray(d.residuals, np.float32)
    if residuals.ndim != 2 or residuals.shape[0] != k or d.presence.shape != (k,):
        raise VprdbError(
            f"{where}: residuals must be ({k}, D) and presence ({k},), "
            f"got {residuals.shape} and {d.presence.shape}"
        )
    clusters = np.asarray(rec.keypoint_clusters, np.int64)
    if clusters.shape != (len(f),) or (clusters.size and (clusters.min() < 0 or clusters.max() >= k)):
        raise VprdbError(f"{where}: keypoint clusters must be {len(f)} values in [0, {k})")
    ps_sum = np.asarray(rec.ps_sum, np.float64)
    if ps_sum.shape != (k,):
        raise VprdbError(f"{where}: ps_sum must be ({k},), got {ps_sum.shape}")
    return residuals, clusters, ps_sum


def _keypoint_rows(pid: int, f: LocalFeatures, clusters: np.ndarray, counts: np.ndarray) -> list[dict]:
    """One row per non-empty cluster: its keypoints, float16 descriptors and scores, in keypoint order."""
    order = np.argsort(clusters, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    dim = int(f.descriptors.shape[1]) if f.descriptors.ndim == 2 else 0
    rows = []
    for c in np.flatnonzero(counts):
        sel = order[starts[c] : starts[c + 1]]
        rows.append(
            {
                "key": pid * KEY_STRIDE + int(c),
                "place_id": pid,
                "cluster": int(c),
                "count": int(counts[c]),
                "dim": dim,
                "xy": to_blob(f.keypoints[sel], "f4"),
                "descriptors": to_blob(f.descriptors[sel], "f2"),
                "scores": to_blob(f.scores[sel], "f2"),
            }
        )
    return rows


def _opt(value: float | None) -> float | None:
    return None if value is None else float(value)


def insert_rows(conn: Connection, table: sa.Table, rows: list[dict]) -> None:
    """Rows (dicts with the same keys) into `table` in one statement, the fastest way the backend has."""
    if rows:
        (_insert_duckdb if conn.dialect.name == "duckdb" else _insert_generic)(conn, table, rows)


def _insert_generic(conn: Connection, table: sa.Table, rows: list[dict]) -> None:
    conn.execute(sa.insert(table), rows)


def _insert_duckdb(conn: Connection, table: sa.Table, rows: list[dict]) -> None:
    """INSERT ... SELECT from the rows registered as a table on the raw DuckDB connection: 3-4x faster
    than binding every blob of a multi-row VALUES statement. Object columns keep None as NULL."""
    columns = list(rows[0])
    listed = ", ".join(columns)
    table_data = {c: np.array([row[c] for row in rows], dtype=object) for c in columns}
    with _registered(conn, table_data) as (raw, name):
        raw.execute(f"INSERT INTO {table.name} ({listed}) SELECT {listed} FROM {name}")


def apply_deltas(
    conn: Connection, table: sa.Table, column: str, stage: dict[str, np.ndarray], add: bool = True
) -> None:
    """Add each staged "delta" to `column` of the rows its key columns name (or, with `add=False`, set
    it), in one UPDATE, the fastest way the backend has."""
    (_apply_duckdb if conn.dialect.name == "duckdb" else _apply_generic)(conn, table, column, stage, add)


def _apply_duckdb(
    conn: Connection, table: sa.Table, column: str, stage: dict[str, np.ndarray], add: bool = True
) -> None:
    """One UPDATE ... FROM a numpy table registered on the raw DuckDB connection (no row copies).

    `stage` holds the table's key columns, by their names, and "delta": added to the column, or with
    `add=False` its new value.
    """
    on = " AND ".join(f"t.{key} = s.{key}" for key in stage if key != "delta")
    value = f"t.{column} + s.delta" if add else "s.delta"
    with _registered(conn, stage) as (raw, name):
        raw.execute(f"UPDATE {table.name} AS t SET {column} = {value} FROM {name} AS s WHERE {on}")


@contextmanager
def _registered(conn: Connection, columns: dict[str, np.ndarray]) -> Iterator[tuple[object, str]]:
    """Numpy columns visible to SQL as a table, for one statement on the raw DuckDB connection."""
    raw = conn.connection.dbapi_connection
    name = f"vprdb_stage_{next(_stage_names)}"
    raw.register(name, columns)
    yield raw, name
    # not reached on error: the aborted transaction refuses it, and its connection is discarded anyway
    raw.unregister(name)


def _apply_generic(
    conn: Connection, table: sa.Table, column: str, stage: dict[str, np.ndarray], add: bool = True
) -> None:
    """Stage the deltas in a temporary table (one executemany), then one UPDATE ... FROM."""
    keys = [key for key in stage if key != "delta"]
    delta_type = sa.Double if stage["delta"].dtype.kind == "f" else sa.BigInteger
    tmp = sa.Table(
        f"vprdb_stage_{next(_stage_names)}",
        sa.MetaData(),
        *(sa.Column(key, sa.BigInteger) for key in keys),
        sa.Column("delta", delta_type),
        prefixes=["TEMPORARY"],
    )
    tmp.create(conn)
    columns = {key: stage[key].tolist() for key in stage}
    conn.execute(
        sa.insert(tmp),
        [dict(zip(columns, row, strict=True)) for row in zip(*columns.values(), strict=True)],
    )
    conn.execute(
        sa.update(table)
        .values({column: table.c[column] + tmp.c.delta if add else tmp.c.delta})
        .where(*(table.c[key] == tmp.c[key] for key in keys))
    )
    # Not on error: the transaction rolls back and the table with it (PostgreSQL's DDL is transactional),
    # and a DROP on a connection the server cut would replace its error by "can't reconnect until
    # invalid transaction is rolled back".
    tmp.drop(conn)
