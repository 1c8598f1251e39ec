"""`MapStore`: a map's domain verbs over SQLAlchemy; the only place the pipeline meets the database.

Reads run in short transactions of their own, so a DuckDB file is held only while one read runs;
writes go through `writer()`, one transaction that holds the map's write lock (DuckDB: the file's
single read-write connection; PostgreSQL: a transaction-scoped advisory lock).
"""

from __future__ import annotations

import functools
import json
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import sqlalchemy as sa
from sqlalchemy.engine import Connection, Transaction

from .. import __version__
from ..config import MapSettings
from ..errors import MapDamagedError, VprdbError
from ..types import LocalFeatures
from ..utility import UtilityState, UtilityView
from ..utility.estimator import FreshEstimates, Moments, Reservoir, reservoir_of
from . import engine as eng
from . import migrate
from .attached import file_identity
from .blobs import from_blob, stack_blobs, to_blob
from .compressed_index import CompressedIndex, IndexModel
from .compressed_index import default_conf as compressed_default_conf
from .index import GlobalIndex
from .reads import (
    codes_in,
    columns,
    keypoints_of,
    place_index,
    reservoir_members,
    slices_of,
    stored_index_model,
    utility_rows,
)
from .records import PlaceIndex, PlaceInfo, TraverseInfo, UtilityRows
from .schema import (
    MAP_TABLES,
    index_model,
    keypoint_bytes,
    keypoints,
    map_meta,
    place_clusters,
    place_codes,
    places,
    traverses,
    utc_now,
)
from .writer import MapWriter

# pg_advisory_xact_lock key of a map's writers: "vprdb" in ASCII; one map per database.
PG_WRITE_LOCK_KEY = 0x7670726462
# Maps this large get a compressed global index (an exact scan of 50k x 1792 float32 is ~360 MB).
EXACT_INDEX_BELOW = 50_000
# The places whose compressed-index code is not stored yet.
_uncoded = ~sa.exists().where(place_codes.c.place_id == places.c.id)


def _reads_stored_arrays(method: Callable) -> Callable:
    """Arrays decoded from the map that do not have the shape its settings give say it is damaged."""

    @functools.wraps(method)
    def reading(self: MapStore, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except ValueError as e:  # BlobError, a reshape, json: the stored bytes are not what was written
            raise MapDamagedError(self._name, (str(e).splitlines() or [type(e).__name__])[0]) from None

    return reading


class MapStore:
    def __init__(self, name: str, url: sa.URL, settings: MapSettings, readonly: bool) -> None:
        self._name = name
        self._url = url
        self._settings = settings
        self._readonly = readonly
        self._engine = eng.make_engine(url, readonly)
        self._held: Connection | None = None
        self._holder: int | None = None  # the thread whose reads share `_held`
        self._snapshot: Transaction | None = None  # the one transaction of a `snapshot` block, once begun
        self._in_snapshot = False
        self._path = eng.duckdb_path(url)
        self._file = _identity(self._path)

    # ------------------------------------------------------------------------------ lifecycle
    @classmethod
    def create(cls, target: str | Path, settings: MapSettings) -> MapStore:
        """A new, empty map at `target`, its schema built by the migrations; refuses an existing map.

        A DuckDB map is built in a hidden file beside `target` and appears under its name only once
        whole, so a killed creation leaves nothing a re-run would trip over.
        """
        name, url = eng.resolve(target)
        eng.claim_new_file(name, url, "choose another path or remove it")
        path = eng.duckdb_path(url)
        if path is None:
            _build(name, url, settings)
        else:
            with eng.new_duckdb_file(name, path, "choose another path or remove it") as tmp:
                _build(name, url.set(database=str(tmp)), settings)
        return cls(name, url, settings, readonly=False)

    @classmethod
    def open(cls, target: str | Path, readonly: bool = False) -> MapStore:
        """An existing map at this vprdb's schema revision (else a one-line error saying what to do)."""
        name, url = eng.resolve(target)
        path = eng.duckdb_path(url)
        if path is not None and not path.exists():
            raise VprdbError(f"map {name} does not exist")
        if path is not None and not eng.looks_like_duckdb_file(path):
            raise VprdbError(f"{name} is not a vprdb map")
        engine = eng.make_engine(url, readonly)
        try:
            with eng.database_errors(name), eng.connect(engine, name, readonly) as conn, conn.begin():
                revision = migrate.current_revision(conn)
                # an older vprdb, killed while creating a DuckDB map, left such a file (a server's creation
                # is one transaction)
                if revision is None and path is not None and not sa.inspect(conn).get_table_names():
                    raise VprdbError(
                        f"{name} is not a vprdb map (it holds no tables: a creation that was cut short?); "
                        "remove it and run again"
                    )
                migrate.check_revision(name, revision)
                settings = _checked_settings(name, conn)
        finally:
            engine.dispose()
        return cls(name, url, settings, readonly)

    def close(self) -> None:
        self._engine.dispose()

    def __enter__(self) -> MapStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def settings(self) -> MapSettings:
        return self._settings

    def reload_settings(self) -> None:
        """Read the settings again (after `MapWriter.set_utility_samples`)."""
        with self._read() as conn:
            self._settings = _checked_settings(self._name, conn)

    @property
    def target(self) -> str:
        return self._name

    @property
    def readonly(self) -> bool:
        return self._readonly

    @contextmanager
    def hold(self) -> Iterator[MapStore]:
        """Reads inside this block, in the thread that opened it, share one connection, opened by the
        first of them: no re-open per read (~15-40 ms on DuckDB), at the price of holding the DuckDB
        file (other processes wait) until the block ends. A block that reads nothing opens nothing;
        other threads' reads open their own."""
        if self._holder is not None:
            yield self
            return
        self._holder = threading.get_ident()
        try:
            yield self
        finally:
            conn, self._held, self._holder = self._held, None, None
            if conn is not None:
                conn.close()

    @contextmanager
    def snapshot(self) -> Iterator[MapStore]:
        """Reads inside this block, in the thread that opened it, see the map as one moment left it: one
        connection and one read transaction (REPEATABLE READ on PostgreSQL, whose default reads each
        statement anew; a DuckDB transaction reads one snapshot anyway). Places another writer commits
        meanwhile are not seen, so what several reads return fits together. Like `hold`, it holds a
        DuckDB file until the block ends: keep it to reads that belong together."""
        with self.hold():
            if self._holder != threading.get_ident() or self._in_snapshot:
                yield self  # another thread's hold (this thread's reads are its own), or nested
                return
            self._in_snapshot = True
            try:
                yield self
            finally:
                tx, self._snapshot, self._in_snapshot = self._snapshot, None, False
                if tx is not None and tx.is_active:
                    tx.rollback()  # it only read

    @contextmanager
    def _read(self) -> Iterator[Connection]:
        with eng.database_errors(self._name):
            if self._holder == threading.get_ident():
                if self._held is None:
                    self._held = self._connect(self._readonly)
                if self._in_snapshot:
                    if self._snapshot is None:
                        self._snapshot = self._held.begin()
                        eng.read_one_snapshot(self._held)
                    yield self._held
                    return
                with self._held.begin():
                    yield self._held
                return
            with self._connect(self._readonly) as conn, conn.begin():
                yield conn

    def _connect(self, readonly: bool) -> Connection:
        """A connection to the map that was opened: DuckDB would make a new, empty file in place of
        one deleted meanwhile (and a writer would fill it), so the file is checked first."""
        if self._file is not None and _identity(self._path) != self._file:
            raise VprdbError(
                f"map {self._name} was deleted or replaced while in use; stopped without writing to it "
                "(what this run committed before went with the old file)"
            )
        return eng.connect(self._engine, self._name, readonly)

    # ---------------------------------------------------------------------------------- writes
    @contextmanager
    def writer(self) -> Iterator[MapWriter]:
        """One transaction with the map's write lock held; an exception rolls everything back."""
        if self._readonly:
            raise VprdbError(f"map {self._name} is open read-only")
        with (
            eng.database_errors(self._name),
            self._connect(readonly=False) as conn,
            conn.begin(),
        ):
            if conn.dialect.name == "postgresql":
                conn.execute(sa.select(sa.func.pg_advisory_xact_lock(PG_WRITE_LOCK_KEY)))
            yield MapWriter(conn, self._settings)

    # ----------------------------------------------------------------------------------- reads
    def _meta(self, *columns: sa.Column) -> sa.Row:
        with self._read() as conn:
            return conn.execute(sa.select(*columns).where(map_meta.c.id == 1)).one()

    @_reads_stored_arrays
    def vocabulary(self) -> np.ndarray | None:
        blob, dim = self._meta(map_meta.c.vocabulary, map_meta.c.vocab_dim)
        return None if blob is None else from_blob(blob, "f4", (self._settings.num_clusters, dim))

    @_reads_stored_arrays
    def geo_origin(self) -> tuple[float, float] | None:
        lat, lon = self._meta(map_meta.c.geo_lat, map_meta.c.geo_lon)
        return None if lat is None else (float(lat), float(lon))

    @_reads_stored_arrays
    def model_versions(self) -> dict[str, str]:
        return json.loads(self._meta(map_meta.c.model_versions)[0])

    @_reads_stored_arrays
    def calibration(self) -> dict[str, float | str] | None:
        """The scoring's calibration stored with the map; None until one is measured."""
        text = self._meta(map_meta.c.calibration)[0]
        return None if text is None else json.loads(text)

    @_reads_stored_arrays
    def es_state(self) -> tuple[np.ndarray, int]:
        blob, n = self._meta(map_meta.c.es_sum, map_meta.c.es_places)
        return from_blob(blob, "f8"), int(n)

    def utility_engine(self) -> str:
        """The engine the map's stored utility sums follow now: "exact" or "sampled"."""
        return self._meta(map_meta.c.utility_engine)[0] or "exact"

    @_reads_stored_arrays
    def utility_history(self) -> list[dict]:
        """Every change of the map's utility engine, oldest first."""
        return json.loads(self._meta(map_meta.c.utility_history)[0] or "[]")

    @_reads_stored_arrays
    def moments(self) -> tuple[np.ndarray | None, int]:
        """The sampled estimator's running sums (float64 vector; None before any) and negative pairs."""
        blob, pairs = self._meta(map_meta.c.utility_moments, map_meta.c.negative_pairs)
        return (None if blob is None else from_blob(blob, "f8")), int(pairs or 0)

    def place_index(self) -> PlaceIndex:
        """Ids, positions and reservoir ranks of every place: 32 bytes a place, no utility rows."""
        with self._read() as conn:
            return place_index(conn)

    @_reads_stored_arrays
    def reservoir(self, place_ids: np.ndarray, positions: np.ndarray) -> Reservoir:
        """The sampled estimator's reservoir of the map whose places are `place_ids` (N,), ascending, at
        `positions` (N, 2): read in the same snapshot, they hold every member."""
        with self._read() as conn:
            return self._reservoir(conn, place_ids, positions)

    def _reservoir(self, conn: Connection, place_ids: np.ndarray, positions: np.ndarray) -> Reservoir:
        s = self._settings
        ids, ranks, slices = reservoir_members(conn, s.num_clusters, s.utility_samples, s.utility_distance)
        at = np.searchsorted(place_ids, ids)
        return reservoir_of(ids, ranks, np.asarray(positions)[at], slices, s.utility_samples)

    def traverses(self) -> list[TraverseInfo]:
        counts = (
            sa.select(places.c.traverse_id, sa.func.count().label("n"))
            .group_by(places.c.traverse_id)
            .subquery()
        )
        stmt = (
            sa.select(traverses, sa.func.coalesce(counts.c.n, 0))
            .outerjoin(counts, counts.c.traverse_id == traverses.c.id)
            .order_by(traverses.c.id)
        )
        with self._read() as conn:
            return [TraverseInfo(int(r[0]), r[1], r[2], r[3], int(r[4])) for r in conn.execute(stmt)]

    def traverse_id(self, name: str) -> int | None:
        with self._read() as conn:
            found = conn.execute(sa.select(traverses.c.id).where(traverses.c.name == eng.utf8(name))).scalar()
        return None if found is None else int(found)

    def place_count(self) -> int:
        with self._read() as conn:
            return int(conn.execute(sa.select(sa.func.count()).select_from(places)).scalar_one())

    def known_sha256(self, traverse_id: int) -> set[str]:
        with self._read() as conn:
            stmt = sa.select(places.c.sha256).where(places.c.traverse_id == traverse_id)
            return set(conn.execute(stmt).scalars())

    @_reads_stored_arrays
    def utility_rows(
        self, after_id: int = 0, slices: bool = True, slice_kind: str | None = None
    ) -> UtilityRows:
        """Places after `after_id` as the utility sees them; `slices=False` skips VLADs and residuals,
        `slice_kind` reads only what that kind of distance slices is cut from."""
        with self._read() as conn:
            return utility_rows(conn, self._settings.num_clusters, after_id, slices, slice_kind=slice_kind)

    @_reads_stored_arrays
    def utility_view(self, fresh: bool = True) -> UtilityView:
        """The map's current utility as readers use it (ES bins, PS rankings), without VLADs or residuals.

        On a map under the sampled estimator the PS values of the places a reader asks for are estimated
        then, against the map as it is now (`FreshEstimates`); `fresh=False` gives the stored estimates.
        """
        s = self._settings
        meta = map_meta.c
        with self.snapshot(), self._read() as conn:  # the sums and the reservoir are the rows' map's
            rows = utility_rows(conn, s.num_clusters, 0, False)
            stmt = sa.select(meta.es_sum, meta.utility_engine, meta.utility_moments, meta.negative_pairs)
            es_blob, engine, moments, pairs = conn.execute(stmt.where(meta.id == 1)).one()
            source = None
            if fresh and engine == "sampled" and moments is not None and len(rows.place_ids):
                values = Moments.from_array(
                    from_blob(moments, "f8"), s.num_clusters, len(rows.place_ids), int(pairs or 0)
                )
                source = self._fresh_estimates(conn, rows, values)
        # both engines store the ES sum over negative pairs
        state = UtilityState(rows.ps_sum, rows.neg_count, from_blob(es_blob, "f8"))
        return UtilityView.build(
            rows.place_ids, rows.traverse_ids, rows.seq_index, rows.positions, rows.presence, state, source
        )

    def _fresh_estimates(self, conn: Connection, rows: UtilityRows, moments: Moments) -> FreshEstimates:
        """The estimator of a sampled map's PS values against the map as `rows` and `moments` hold it;
        it reads the slices of the places it estimates when asked."""
        s = self._settings
        reservoir = self._reservoir(conn, rows.place_ids, rows.positions)
        place_ids = rows.place_ids

        def read(wanted: np.ndarray) -> np.ndarray:
            with self._read() as c:
                got, cut = slices_of(c, s.num_clusters, place_ids[wanted].tolist(), s.utility_distance)
            if len(got) != len(wanted):
                raise MapDamagedError(self._name, "a place of the utility view has no VLAD or residuals")
            return cut

        return FreshEstimates(read, rows.positions, rows.presence, moments, reservoir, s.positive_radius)

    @_reads_stored_arrays
    def global_index(
        self, exact_below: int = EXACT_INDEX_BELOW, conf: dict | None = None, chunk: int = 10_000
    ) -> GlobalIndex | CompressedIndex:
        """Every place's VLAD vector in memory: exact below `exact_below` places, else compressed.

        A compressed index is read from the map's stored model and codes when it has them (places
        without a code, stored before the model or by an older vprdb, are projected from their VLADs);
        otherwise, or with `conf`, it is fitted now on an even sample of the map (`fit_global_index`).
        Reads go about `chunk` places at a time: a read holds its blobs about three times over (the
        result, the bytes, the matrix).
        """
        n = self.place_count()
        if n < exact_below:
            ids, vectors = self._vlads(sa.true())
            return GlobalIndex(ids, vectors)
        stored = self.stored_index()
        if stored is None or conf is not None:
            index = self.fit_global_index(n, conf, chunk)
            for ids, vectors in self._vlad_chunks(sa.true(), chunk):
                index.add(ids, vectors)
            return index
        index = CompressedIndex.from_model(stored[0])
        dim = stored[0].components.shape[0]
        with self._read() as conn:
            top = int(conn.execute(sa.select(sa.func.max(place_codes.c.place_id))).scalar() or 0)
        for lo in range(0, top, chunk):
            with self._read() as conn:
                ids, lists, codes = codes_in(conn, lo + 1, lo + chunk, dim)
            index.add_encoded(ids, lists, codes)
        if len(index) < n:
            for ids, vectors in self._vlad_chunks(_uncoded, chunk):
                index.add(ids, vectors)
        return index

    def fit_global_index(self, n: int, conf: dict | None = None, chunk: int = 10_000) -> CompressedIndex:
        """An empty compressed index fitted on an even sample of the map's n places, read `chunk`
        ranges at a time, so the full vectors of a large map never sit in memory together (1M x 1792
        float32 = 7.2 GB)."""
        conf = {**compressed_default_conf, **(conf or {})}
        step = max(1, n // max(conf["train_size"], conf["pca_samples"]))
        sample = np.concatenate([v for _, v in self._vlad_chunks(places.c.id % step == 0, step * chunk)])
        return CompressedIndex.fit(sample, n, conf)

    @_reads_stored_arrays
    def stored_index(self) -> tuple[IndexModel, int] | None:
        """The stored compressed-index model and the map size it was fitted at (None: not stored)."""
        with self._read() as conn:
            return stored_index_model(conn)

    def index_due(self, above: int = EXACT_INDEX_BELOW) -> bool:
        """Whether the map is large enough for a compressed index and lacks it or some codes of it."""
        fitted_at, coded, n = self.index_status()
        return n >= above and (fitted_at is None or coded < n)

    def index_status(self) -> tuple[int | None, int, int]:
        """(map size the stored index was fitted at or None, places with a code, places)."""
        with self._read() as conn:
            fitted_at = conn.execute(sa.select(index_model.c.fitted_places)).scalar()
            coded = int(conn.execute(sa.select(sa.func.count()).select_from(place_codes)).scalar_one())
        return (None if fitted_at is None else int(fitted_at)), coded, self.place_count()

    def store_global_index(
        self, refit: bool = False, chunk: int = 10_000, progress: Callable[[int, int], None] | None = None
    ) -> tuple[bool, int]:
        """Fit the compressed index and store it in the map (when it has none, or with `refit`), then
        write the code of every place that lacks one, `chunk` places a transaction: an interrupted
        run keeps what it wrote, and readers project the rest. Returns (fitted, codes written).

        Once stored, each new place gets its code with the place (`MapWriter.add_places`)."""
        stored = None if refit else self.stored_index()
        if stored is None:
            n = self.place_count()
            model = self.fit_global_index(n, None, chunk).model
            with self.writer() as w:
                w.set_index_model(model, n)
        else:
            model = stored[0]
        _, coded, n = self.index_status()
        index = CompressedIndex.from_model(model)
        done = 0
        for ids, vectors in self._vlad_chunks(_uncoded, chunk):
            with self.writer() as w:
                w.add_codes(index, ids, vectors)
            done += len(ids)
            if progress is not None:
                progress(done, n - coded)
        return stored is None, done

    def _vlad_chunks(
        self, where: sa.ColumnElement, ids_per_chunk: int
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """The places `where` selects, in id order, a range of `ids_per_chunk` ids at a time: a range
        reads only the row groups that hold it, where `ORDER BY id LIMIT` would sort the blobs of every
        selected place (1.4 GB to read 10k VLADs of a 100k-place map)."""
        with self._read() as conn:
            top = conn.execute(sa.select(sa.func.max(places.c.id))).scalar() or 0
        for lo in range(0, int(top), ids_per_chunk):
            ids, vectors = self._vlads(where & places.c.id.between(lo + 1, lo + ids_per_chunk))
            if len(ids):
                yield ids, vectors

    def _vlads(self, where: sa.ColumnElement) -> tuple[np.ndarray, np.ndarray]:
        stmt = sa.select(places.c.id, places.c.vlad).where(where).order_by(places.c.id)
        with self._read() as conn:
            ids, vlads = columns(conn, stmt)
        dim = len(vlads[0]) // 4 if len(ids) else 0
        return np.asarray(ids, np.int64), stack_blobs(vlads, "f4", (len(ids), dim))

    @_reads_stored_arrays
    def keypoints(
        self, place_ids: Sequence[int], kept: Mapping[int, np.ndarray] | None = None
    ) -> dict[int, tuple[LocalFeatures, np.ndarray]]:
        """Each place's keypoints of its kept clusters (all when `kept` is None), and their clusters.

        One query for all places. Keypoints come back grouped by cluster (ascending), in their original
        order within a cluster; descriptors and scores went through float16.
        """
        with self._read() as conn:
            return keypoints_of(conn, self._settings.num_clusters, place_ids, kept)

    @_reads_stored_arrays
    def keypoint_counts(self) -> tuple[np.ndarray, np.ndarray]:
        """(place_ids (N,), keypoints per cluster (N, K)), without reading any keypoint."""
        k = self._settings.num_clusters
        stmt = sa.select(place_clusters.c.place_id, place_clusters.c.num_keypoints).order_by(
            place_clusters.c.place_id, place_clusters.c.cluster
        )
        with self._read() as conn:
            ids, counts = columns(conn, stmt)
        return np.asarray(ids, np.int64)[::k].copy(), np.asarray(counts, np.int64).reshape(-1, k)

    def bytes_per_keypoint(self) -> int:
        """What one stored keypoint costs in its cluster's row; 0 while the map holds no keypoint."""
        with self._read() as conn:
            dim = conn.execute(sa.select(keypoints.c.dim).limit(1)).scalar()
        return 0 if dim is None else keypoint_bytes(dim)

    def file_bytes(self) -> int | None:
        """Size on disk of a DuckDB map (its file and write-ahead log); None for a server database."""
        path = eng.duckdb_path(self._url)
        if path is None:
            return None
        return sum(p.stat().st_size for p in (path, path.with_name(path.name + ".wal")) if p.exists())

    def place(self, place_id: int) -> PlaceInfo:
        cols = (
            [places.c[n] for n in ("id", "traverse_id")]
            + [traverses.c.name]
            + [
                places.c[n]
                for n in (
                    "seq_index",
                    "x",
                    "y",
                    "lat",
                    "lon",
                    "timestamp",
                    "original_path",
                    "sha256",
                    "num_keypoints",
                )
            ]
        )
        stmt = (
            sa.select(*cols)
            .join(traverses, traverses.c.id == places.c.traverse_id)
            .where(places.c.id == place_id)
        )
        with self._read() as conn:
            row = conn.execute(stmt).one_or_none()
        if row is None:
            raise VprdbError(f"{self._name}: no place with id {place_id}")
        return PlaceInfo(*row)

    def _place_column(self, place_id: int, *columns: sa.Column) -> sa.Row:
        with self._read() as conn:
            row = conn.execute(sa.select(*columns).where(places.c.id == place_id)).one_or_none()
        if row is None:
            raise VprdbError(f"{self._name}: no place with id {place_id}")
        return row

    def place_image(self, place_id: int) -> bytes:
        """The stored JPEG at working resolution."""
        return self._place_column(place_id, places.c.image)[0]

    @_reads_stored_arrays
    def place_assignment(self, place_id: int) -> np.ndarray:
        """(h, w) int16 hard cluster assignment of the place's feature grid."""
        blob, h, w = self._place_column(place_id, places.c.assignment, places.c.assign_h, places.c.assign_w)
        return from_blob(blob, "i2", (h, w))

    def table_bytes(self) -> dict[str, int]:
        """Approximate bytes per table: the lengths of its blobs plus 8 bytes per other value."""
        out = {}
        with self._read() as conn:
            for table in (map_meta, traverses, places, place_clusters, keypoints):
                blobs = [c for c in table.c if isinstance(c.type, sa.LargeBinary)]
                others = len(table.c) - len(blobs)
                parts = [sa.func.coalesce(sa.func.sum(sa.func.octet_length(c)), 0) for c in blobs]
                row = conn.execute(sa.select(sa.func.count(), *parts).select_from(table)).one()
                out[table.name] = int(row[0]) * 8 * others + sum(int(v) for v in row[1:])
        return out


def _identity(path: Path | None) -> tuple[int, int] | None:
    """(device, inode) of a DuckDB map's file; None for a server database, (-1, -1) for a file that is
    gone."""
    return None if path is None else (file_identity(path) or (-1, -1))


def _build(name: str, url: sa.URL, settings: MapSettings) -> None:
    """The schema and the map record of a new map, in one transaction (nothing at all on failure)."""
    engine = eng.make_engine(url, readonly=False)
    try:
        with eng.database_errors(name), eng.connect(engine, name, readonly=False) as conn:
            with conn.begin():
                inspector = sa.inspect(conn)
                if any(inspector.has_table(t) for t in (migrate.VERSION_TABLE, *MAP_TABLES)):
                    raise VprdbError(f"{name} already holds a vprdb map (or tables of the same names)")
                migrate.run_upgrade(conn)
                conn.execute(
                    sa.insert(map_meta).values(
                        id=1,
                        settings=settings.to_json(),
                        model_versions=json.dumps({"vprdb": __version__}),
                        created_at=utc_now(),
                        es_sum=to_blob(np.zeros(settings.num_clusters), "f8"),
                        es_places=0,
                        utility_engine=settings.utility_estimator,
                        utility_history=json.dumps(
                            [{"engine": settings.utility_estimator, "places": 0, "reason": "created"}]
                        ),
                    )
                )
            if conn.dialect.name == "duckdb":  # everything into the file itself, none left in a WAL
                conn.exec_driver_sql("CHECKPOINT")
    finally:
        engine.dispose()


def _checked_settings(name: str, conn: Connection) -> MapSettings:
    """The map's settings, and a look at whether its stored arrays agree with them (a changed K, a
    settings row edited by hand or overwritten): cheap, one row each."""
    row = conn.execute(
        sa.select(map_meta.c.settings, map_meta.c.es_sum, map_meta.c.vocabulary, map_meta.c.vocab_dim).where(
            map_meta.c.id == 1
        )
    ).one_or_none()
    if row is None:
        raise VprdbError(f"{name} is not a vprdb map (it has no map record)")
    text, es_sum, vocabulary, vocab_dim = row
    try:
        settings = MapSettings.from_json(text)
    except (ValueError, TypeError, AttributeError, VprdbError) as e:
        raise MapDamagedError(name, f"its settings record does not read ({str(e).splitlines()[0]})") from None
    k = settings.num_clusters
    if not isinstance(es_sum, bytes) or len(es_sum) != 8 * k:
        size = len(es_sum) // 8 if isinstance(es_sum, bytes) else 0
        raise MapDamagedError(name, f"its settings say K={k} but its ES sums hold {size} clusters")
    if vocabulary is not None and (not vocab_dim or len(vocabulary) != 4 * k * vocab_dim):
        raise MapDamagedError(name, f"its vocabulary is not {k} x {vocab_dim} values (K={k})")
    first = sa.select(sa.func.min(places.c.id)).scalar_subquery()
    rows = conn.execute(
        sa.select(sa.func.count()).select_from(place_clusters).where(place_clusters.c.place_id == first)
    ).scalar_one()
    if rows and rows != k:
        raise MapDamagedError(name, f"its settings say K={k} but its places have {rows} cluster rows")
    return settings
