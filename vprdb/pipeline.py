"""The two data flows: Ingestor (frames -> map) and Localizer (frame -> best place).

ingest: frame -> decode -> encode_global -> extract_local -> utility update -> store (a transaction per batch)
query:  frame -> decode -> encode_global -> retrieve top C -> load kept keypoints -> match -> score -> rerank
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from threadpoolctl import threadpool_limits

from . import geo, utility
from .config import MapSettings, QuerySettings, SequenceSettings
from .errors import BadFrameError, VprdbError
from .images import decode_image, encode_jpeg, sha256_bytes, to_working
from .models import LocalFeatures, get_encoder, get_extractor, get_matcher, keypoint_clusters
from .models.base import GlobalDescription
from .sequence import PlaceFilter
from .sources import Frame
from .store import MapStore, PlaceRecord

EventSink = Callable[[str, dict], None]


def _no_events(kind: str, payload: dict) -> None:
    """Default sink: the library never prints; the CLI passes its own."""


def build_encoder(settings: MapSettings, vocabulary: np.ndarray | None) -> object:
    encoder = get_encoder(
        settings.encoder, num_clusters=settings.num_clusters, weights=settings.encoder_weights
    )
    if vocabulary is not None and encoder.needs_vocabulary:
        encoder.set_vocabulary(vocabulary)
    return encoder


def build_extractor(settings: MapSettings) -> object:
    return get_extractor(
        settings.extractor, max_keypoints=settings.max_keypoints, weights=settings.extractor_weights
    )


def build_matcher(name: str, settings: MapSettings, estimator: str | None = None) -> object:
    """A matcher for the map's descriptors; `estimator` applies to mnn-ransac (others refuse it)."""
    return get_matcher(name, extractor=settings.extractor, estimator=estimator)


# ----------------------------------------------------------------------------------------------- ingest


@dataclass
class PreparedFrame:
    """A decoded frame at working resolution, with the identity and position the map needs."""

    frame: Frame
    image: np.ndarray
    sha256: str
    position: tuple[float, float]
    latlon: tuple[float, float] | None


@dataclass
class IngestReport:
    ingested: int = 0
    duplicates: int = 0
    bad: int = 0
    seconds: float = 0.0
    load_seconds: float = 0.0  # of `seconds`: reading the map's utility state, once a run (grows with N)
    errors: list[str] = field(default_factory=list)

    @property
    def rate(self) -> float:
        return self.ingested / self.seconds if self.seconds > 0 else 0.0


def prepare_frame(frame: Frame, settings: MapSettings) -> tuple[np.ndarray, str]:
    """Decode one frame to working resolution and hash what identifies it (the file's bytes)."""
    if frame.error:
        raise BadFrameError(f"{frame.name}: {frame.error}")
    if frame.image is not None:
        native = frame.image
        digest = sha256_bytes(np.ascontiguousarray(native).tobytes())
    elif frame.data is not None:
        native = decode_image(frame.data, frame.name)
        digest = sha256_bytes(frame.data)
    else:
        raise BadFrameError(f"{frame.name}: no image data")
    return to_working(native, (settings.width, settings.height)), digest


class Ingestor:
    """Adds a traverse to a map, batch by batch, each batch one transaction (whole places or nothing)."""

    def __init__(
        self, store: MapStore, *, batch_size: int = 8, strict: bool = False, events: EventSink = _no_events
    ) -> None:
        self.store = store
        self.settings = store.settings
        self.batch_size = batch_size
        self.strict = strict
        self.events = events
        self.encoder = build_encoder(self.settings, store.vocabulary())
        self.extractor = build_extractor(self.settings)

    # -- helpers -----------------------------------------------------------------------------------

    def _position(self, frame: Frame, origin: tuple[float, float] | None) -> tuple[float, float]:
        if self.settings.position_kind == "frames":
            return float(frame.index), 0.0
        if frame.x is not None and frame.y is not None:
            return float(frame.x), float(frame.y)
        if frame.lat is not None and frame.lon is not None and origin is not None:
            return geo.latlon_to_local(frame.lat, frame.lon, origin)
        raise BadFrameError(
            f"{frame.name}: no position (this map uses metric positions: "
            "give x,y or lat,lon in the manifest or --positions)"
        )

    def _prepared(
        self, frames: Iterable[Frame], known: set[str], report: IngestReport
    ) -> Iterator[PreparedFrame]:
        origin = self.store.geo_origin()
        for frame in frames:
            try:
                if frame.error:
                    raise BadFrameError(f"{frame.name}: {frame.error}")
                if origin is None and frame.lat is not None and frame.lon is not None:
                    origin = (float(frame.lat), float(frame.lon))
                    with self.store.writer() as w:
                        w.set_geo_origin(*origin)
                position = self._position(frame, origin)
                if not np.all(np.isfinite(position)):
                    raise BadFrameError(f"{frame.name}: position is NaN")
                image, digest = prepare_frame(frame, self.settings)
            except BadFrameError as exc:
                if self.strict:
                    raise VprdbError(f"{exc} (stopped: --strict)") from exc
                report.bad += 1
                report.errors.append(str(exc))
                self.events("bad", {"frame": frame.name, "error": str(exc)})
                continue
            if digest in known:
                report.duplicates += 1
                self.events("duplicate", {"frame": frame.name})
                continue
            known.add(digest)
            latlon = (
                (float(frame.lat), float(frame.lon))
                if frame.lat is not None and frame.lon is not None
                else None
            )
            yield PreparedFrame(frame, image, digest, position, latlon)

    def _fit_vocabulary(self, first: list[PreparedFrame]) -> np.ndarray:
        """Fit the map's fixed vocabulary on the first traverse; returns the features to reuse."""
        feats = self.encoder.features(np.stack([p.image for p in first]))
        cells = feats.transpose(0, 2, 3, 1).reshape(-1, feats.shape[1])
        centroids = self.encoder.fit_vocabulary(cells, seed=self.settings.seed)
        with self.store.writer() as w:
            existing = w.vocabulary()
            if existing is None:
                w.set_vocabulary(centroids)
            else:  # another writer fitted it first: one vocabulary per map (features do not depend on it)
                centroids = existing
                self.encoder.set_vocabulary(centroids)
        self.events("vocabulary", {"frames": len(first), "clusters": int(centroids.shape[0])})
        return feats

    def _describe(self, batch: list[PreparedFrame], feats: np.ndarray | None) -> list[GlobalDescription]:
        if feats is None:
            feats = self.encoder.features(np.stack([p.image for p in batch]))
        return self.encoder.describe(feats)

    # -- the flow ----------------------------------------------------------------------------------

    def run(self, frames: Iterable[Frame], traverse: str, conditions: str = "") -> IngestReport:
        report = IngestReport()
        start = time.perf_counter()
        with self.store.writer() as w:
            traverse_id = w.ensure_traverse(traverse, conditions)
        known = self.store.known_sha256(traverse_id)
        t_load = time.perf_counter()
        state = MapUtilityState.load(self.store)
        report.load_seconds = time.perf_counter() - t_load
        prepared = self._prepared(frames, known, report)

        pending_feats: np.ndarray | None = None
        if self.encoder.needs_vocabulary and self.encoder.vocabulary is None:
            first = [p for _, p in zip(range(self.settings.vocabulary_frames), prepared, strict=False)]
            if not first:
                report.seconds = time.perf_counter() - start
                return report
            pending_feats = self._fit_vocabulary(first)
            batches: Iterator[list[PreparedFrame]] = _chain_batches(first, prepared, self.batch_size)
        else:
            batches = _batches(prepared, self.batch_size)

        offset = 0
        for batch in batches:
            feats = None
            if pending_feats is not None and offset < len(pending_feats):
                feats = pending_feats[offset : offset + len(batch)]
                offset += len(batch)
            descriptions = self._describe(batch, feats)
            locals_ = [self.extractor.extract(p.image) for p in batch]
            records = [
                self._record(traverse_id, p, d, f)
                for p, d, f in zip(batch, descriptions, locals_, strict=True)
            ]
            state.commit(self.store, records)
            report.ingested += len(records)
            self.events("batch", {"ingested": report.ingested, "places": state.n})
        report.seconds = time.perf_counter() - start
        return report

    def _record(
        self, traverse_id: int, p: PreparedFrame, d: GlobalDescription, f: LocalFeatures
    ) -> PlaceRecord:
        size = (self.settings.width, self.settings.height)
        return PlaceRecord(
            traverse_id=traverse_id,
            seq_index=p.frame.index,
            image_jpeg=encode_jpeg(p.image, self.settings.jpeg_quality),
            original_path=p.frame.path or p.frame.name,
            sha256=p.sha256,
            x=p.position[0],
            y=p.position[1],
            lat=p.latlon[0] if p.latlon else None,
            lon=p.latlon[1] if p.latlon else None,
            timestamp=p.frame.timestamp,
            description=d,
            features=f,
            keypoint_clusters=keypoint_clusters(f.keypoints, d.assignment, size),
            ps_sum=np.zeros(self.settings.num_clusters),
            neg_count=0,
        )


def _batches(items: Iterable[PreparedFrame], size: int) -> Iterator[list[PreparedFrame]]:
    batch: list[PreparedFrame] = []
    for item in items:
        batch.append(item)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def _chain_batches(
    first: list[PreparedFrame], rest: Iterable[PreparedFrame], size: int
) -> Iterator[list[PreparedFrame]]:
    """Batches of the frames the vocabulary was fitted on, then of the rest of the stream."""
    for i in range(0, len(first), size):
        yield first[i : i + size]
    yield from _batches(rest, size)


class MapUtilityState:
    """The in-memory mirror of the map's utility sums, kept in step with the store batch by batch."""

    def __init__(self, settings: MapSettings, rows, es_sum: np.ndarray) -> None:
        self.settings = settings
        self.place_ids: list[int] = [int(i) for i in rows.place_ids]
        arrays = {}
        if self.place_ids:
            arrays = {
                "slices": utility.distance_slices(rows.vlad, rows.residuals, settings.utility_distance),
                "presence": rows.presence,
                "positions": rows.positions,
                "ps_sum": rows.ps_sum,
                "neg_count": rows.neg_count,
                "es_sum": es_sum,
            }
        self.engine = utility.IncrementalUtility(settings.num_clusters, settings.positive_radius, **arrays)

    @classmethod
    def load(cls, store: MapStore) -> MapUtilityState:
        return cls(store.settings, store.utility_rows(), store.es_state()[0])

    @property
    def n(self) -> int:
        return self.engine.n

    def _slices(self, d: GlobalDescription) -> np.ndarray:
        k = self.settings.num_clusters
        return utility.distance_slices(
            d.vlad.reshape(1, -1), d.residuals.reshape(1, k, -1), self.settings.utility_distance
        )[0]

    def _catch_up(self, rows) -> None:
        """Replay places other writers committed since we last looked, in commit (id) order.

        Writers are serialised by the map's write lock, so replaying them reproduces exactly the sums
        the database already holds; their updates are not written again.
        """
        slices = utility.distance_slices(rows.vlad, rows.residuals, self.settings.utility_distance)
        for i, place_id in enumerate(rows.place_ids):
            self.engine.add(slices[i], rows.presence[i], rows.positions[i])
            self.place_ids.append(int(place_id))

    def commit(self, store: MapStore, records: list[PlaceRecord]) -> None:
        """Store a batch of places and their utility updates in one transaction."""
        with store.writer() as w:
            foreign = w.rows_after(self.place_ids[-1] if self.place_ids else 0)
            if len(foreign.place_ids):
                self._catch_up(foreign)
            n_old = self.n
            ps_delta = np.zeros((n_old, self.settings.num_clusters))
            neg_delta = np.zeros(n_old, np.int64)
            new_index = []
            for rec in records:
                update = self.engine.add(
                    self._slices(rec.description), rec.description.presence, np.array([rec.x, rec.y], float)
                )
                old = update.touched < n_old
                np.add.at(ps_delta, update.touched[old], update.ps_delta[old])
                np.add.at(neg_delta, update.touched[old], update.neg_delta[old])
                new_index.append(self.n - 1)
            state = self.engine.state
            for rec, i in zip(records, new_index, strict=True):
                rec.ps_sum = state.ps_sum[i].copy()
                rec.neg_count = int(state.neg_count[i])
            ids = w.add_places(records)
            touched = np.flatnonzero(neg_delta)
            if touched.size:
                w.add_utility(
                    np.asarray(self.place_ids, np.int64)[touched], ps_delta[touched], neg_delta[touched]
                )
            w.set_es(state.es_sum, self.n)
        self.place_ids.extend(ids)


# ---------------------------------------------------------------------------------------------- query


@dataclass
class Candidate:
    place_id: int
    global_distance: float
    score: float = 0.0
    inliers: int = 0
    kept_keypoints: int = 0


@dataclass
class QueryResult:
    candidates: list[Candidate]  # reranked: best first
    query_keypoints: int
    timings_ms: dict[str, float]
    features: LocalFeatures | None = None
    matches: dict[int, object] | None = None  # place_id -> MatchResult (for the viewer)

    @property
    def best(self) -> Candidate:
        return self.candidates[0]


class Localizer:
    """Answers queries against a map opened read-only: retrieval, kept-keypoint matching, rerank."""

    def __init__(self, store: MapStore, query: QuerySettings = QuerySettings()) -> None:
        self.store = store
        self.settings = store.settings
        self.query = query
        if store.place_count() == 0:
            raise VprdbError(f"{store.target}: the map has no places yet (ingest a traverse first)")
        self.encoder = build_encoder(self.settings, store.vocabulary())
        self.extractor = build_extractor(self.settings)
        self.matcher = build_matcher(query.matcher or self.settings.matcher, self.settings, query.estimator)
        self.index = store.global_index()
        self.view = UtilityView.from_store(store)
        self.kept = self.view.kept_masks(query.mode, query.top_x, query.clusters)
        self.size = (self.settings.width, self.settings.height)
        self.traverse_names = {t.id: t.name for t in store.traverses()}
        self.cache = KeptKeypointCache(store, self.kept, self.view.row, query.cache_places)
        self._pool = ThreadPoolExecutor(max(1, query.threads))
        # The pool verifies one candidate per thread; each mutual-NN product then ran OpenBLAS's own
        # threads on top (numpy's and OpenCV's copies), oversubscribing the cores: single-threaded BLAS
        # took a GardensPoint stream from 3.0 to 4.1 frames/s with USAC (RANSAC 1.42 -> 1.75).
        self._blas = threadpool_limits(1, user_api="blas") if query.threads > 1 else None

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        if self._blas is not None:
            self._blas.restore_original_limits()
            self._blas = None

    def place_meta(self, place_id: int) -> dict:
        """Where a place is, from the in-memory view (no database read on the hot path)."""
        i = self.view.row[place_id]
        x, y = (float(v) for v in self.view.positions[i])
        return {
            "id": place_id,
            "traverse": self.traverse_names.get(int(self.view.traverse_ids[i]), "?"),
            "seq_index": int(self.view.seq_index[i]),
            "x": None if np.isnan(x) else x,
            "y": None if np.isnan(y) else y,
        }

    def observe(self, image: np.ndarray) -> tuple[GlobalDescription, LocalFeatures, dict[str, float]]:
        """The two network passes over a query image."""
        t0 = time.perf_counter()
        description = self.encoder.encode(image[None])[0]
        t1 = time.perf_counter()
        features = self.extractor.extract(image)
        t2 = time.perf_counter()
        return description, features, {"global": (t1 - t0) * 1e3, "local": (t2 - t1) * 1e3}

    def shortlist(
        self, description: GlobalDescription, top_c: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        ids, dists = self.index.search(description.vlad, top_c or self.query.top_c)
        return ids[0], dists[0]

    def verify(
        self, features: LocalFeatures, ids: np.ndarray, dists: np.ndarray, refs: dict[int, LocalFeatures]
    ) -> tuple[list[Candidate], list]:
        """Match against each candidate's kept keypoints; the paper's score: inliers / (n_q + n_ref)."""
        results = list(self._pool.map(lambda i: self.matcher.match(features, refs[int(i)], self.size), ids))
        candidates = []
        for i, dist, res in zip(ids, dists, results, strict=True):
            n_ref = len(refs[int(i)])
            total = len(features) + n_ref
            candidates.append(
                Candidate(
                    int(i), float(dist), res.num_inliers / total if total else 0.0, res.num_inliers, n_ref
                )
            )
        return candidates, results

    def localize(
        self, image: np.ndarray, *, decode_ms: float = 0.0, keep_matches: bool = False
    ) -> QueryResult:
        t0 = time.perf_counter()
        description, features, t = self.observe(image)
        t1 = time.perf_counter()
        ids, dists = self.shortlist(description)
        t2 = time.perf_counter()
        refs = self.cache.get([int(i) for i in ids])
        t3 = time.perf_counter()
        candidates, results = self.verify(features, ids, dists, refs)
        t4 = time.perf_counter()
        ranked = rerank(candidates)
        t5 = time.perf_counter()
        timings = {
            "decode": decode_ms,
            **t,
            "retrieve": (t2 - t1) * 1e3,
            "load": (t3 - t2) * 1e3,
            "match": (t4 - t3) * 1e3,
            "score": (t5 - t4) * 1e3,
            "total": decode_ms + (t5 - t0) * 1e3,
        }
        matches = {int(i): r for i, r in zip(ids, results, strict=True)} if keep_matches else None
        return QueryResult(ranked, len(features), timings, features if keep_matches else None, matches)


class KeptKeypointCache:
    """The kept keypoints of recently retrieved places, least recently used evicted first.

    Consecutive frames of a stream retrieve mostly the same places, so most candidates are served from
    memory and the map is read (one query for all misses) only for the new ones.
    """

    def __init__(self, store: MapStore, kept: np.ndarray, row: dict[int, int], capacity: int) -> None:
        self.store = store
        self.kept = kept
        self.row = row
        self.capacity = max(0, capacity)
        self._items: OrderedDict[int, LocalFeatures] = OrderedDict()

    def __len__(self) -> int:
        return len(self._items)

    def get(self, place_ids: list[int]) -> dict[int, LocalFeatures]:
        missing = [p for p in place_ids if p not in self._items]
        loaded = {}
        if missing:
            rows = self.store.keypoints(missing, {p: self.kept[self.row[p]] for p in missing})
            loaded = {p: feats for p, (feats, _) in rows.items()}
        out = {p: loaded[p] if p in loaded else self._items[p] for p in place_ids}
        for p in place_ids:
            self._items[p] = out[p]
            self._items.move_to_end(p)
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)
        return out


def rerank(candidates: list[Candidate]) -> list[Candidate]:
    """Best score first; ties keep the global retrieval order."""
    order = sorted(range(len(candidates)), key=lambda j: (-candidates[j].score, j))
    return [candidates[j] for j in order]


@dataclass
class UtilityView:
    """The map's utility as the query sees it: ES bins, PS rankings and presence, row per place."""

    place_ids: np.ndarray
    traverse_ids: np.ndarray
    seq_index: np.ndarray
    positions: np.ndarray
    presence: np.ndarray
    ps: np.ndarray
    es: np.ndarray
    es_high: np.ndarray
    row: dict[int, int]

    @classmethod
    def from_store(cls, store: MapStore) -> UtilityView:
        rows = store.utility_rows(slices=False)
        es_sum, _ = store.es_state()
        state = utility.UtilityState(rows.ps_sum, rows.neg_count, es_sum)
        es = utility.es_values(state)
        return cls(
            rows.place_ids,
            rows.traverse_ids,
            rows.seq_index,
            rows.positions,
            rows.presence,
            utility.ps_values(state),
            es,
            utility.es_bins(es),
            {int(p): i for i, p in enumerate(rows.place_ids)},
        )

    def ranking(self, i: int) -> np.ndarray:
        return utility.ps_ranking(self.ps[i], self.presence[i])

    def kept_masks(self, mode: str, top_x: int | None = None, clusters: tuple[int, ...] = ()) -> np.ndarray:
        """(N, K) bool: the clusters whose keypoints each place keeps under a selection mode."""
        out = np.zeros(self.presence.shape, bool)
        for i in range(len(self.place_ids)):
            out[i] = utility.select_clusters(
                mode, self.ranking(i), self.presence[i], self.es_high, top_x=top_x, clusters=clusters
            )
        return out


def localize_frames(
    localizer: Localizer, frames: Iterable[Frame], keep_matches: bool = False
) -> Iterator[tuple[Frame, QueryResult | None, str | None]]:
    """Stream frames through a localizer; a bad frame yields its error and the stream goes on."""
    for frame in frames:
        t0 = time.perf_counter()
        try:
            image, _ = prepare_frame(frame, localizer.settings)
        except BadFrameError as exc:
            yield frame, None, str(exc)
            continue
        decode_ms = (time.perf_counter() - t0) * 1e3
        yield frame, localizer.localize(image, decode_ms=decode_ms, keep_matches=keep_matches), None


class TrajectoryTracker:
    """`query --sequence`: a causal place filter over a Localizer's per-frame shortlists.

    It starts afresh every `reset_every` frames (0: never) and after a pause longer than `reset_gap_s`
    between frames (a new batch of files in a watched folder is a new stream).
    """

    def __init__(
        self,
        localizer: Localizer,
        settings: SequenceSettings = SequenceSettings(),
        reset_every: int = 0,
        reset_gap_s: float = 30.0,
    ) -> None:
        self.localizer = localizer
        view = localizer.view
        self.filter = PlaceFilter(view.traverse_ids, view.seq_index, settings)
        self.reset_every = reset_every
        self.reset_gap_s = reset_gap_s
        self.frames = 0
        self.last_time: float | None = None

    def step(self, result: QueryResult, now: float | None = None) -> dict:
        now = time.monotonic() if now is None else now
        restarted = (self.reset_every and self.frames and self.frames % self.reset_every == 0) or (
            self.last_time is not None and now - self.last_time > self.reset_gap_s
        )
        if restarted:
            self.filter.reset()
        self.frames += 1
        self.last_time = now
        view = self.localizer.view
        rows = np.array([view.row[c.place_id] for c in result.candidates], int)
        out = self.filter.update(rows, np.array([c.score for c in result.candidates]))
        meta = self.localizer.place_meta
        return {
            "place": meta(int(view.place_ids[out.place])),
            "answer": meta(int(view.place_ids[out.answer])),
            "mass": round(out.mass, 4),
            "speed": out.speed,
            "trusted": out.trusted,
            "jumped": out.jumped,
            "reset": bool(restarted),
        }
