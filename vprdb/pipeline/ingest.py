"""Ingest: frames -> decode -> encode_global -> extract_local -> utility update -> store.

Each batch of places is one transaction: its rows, the utility increments it causes to existing places
and the new ES sums are stored together or not at all.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from .. import geo, utility
from ..config import MapSettings
from ..errors import BadFrameError, EngineMovedError, VprdbError
from ..images import encode_jpeg
from ..sources import Frame
from ..store import MapStore, PlaceRecord
from ..types import GlobalDescription, LocalFeatures, keypoint_clusters
from ..utility.estimator import content_rank
from .batches import prepare_batch
from .components import build_encoder, build_extractor
from .estimation import SampledMapState, switch_estimator
from .frames import prepare_frame

EventSink = Callable[[str, dict], None]


def _no_events(kind: str, payload: dict) -> None:
    """Default sink: the library never prints; the CLI passes its own."""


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


class Ingestor:
    """Adds a traverse to a map, batch by batch, each batch one transaction (whole places or nothing)."""

    def __init__(
        self, store: MapStore, *, batch_size: int = 8, strict: bool = False, events: EventSink = _no_events
    ) -> None:
        if not isinstance(batch_size, int) or batch_size < 1:
            raise VprdbError(f"batch size must be an integer >= 1 (got {batch_size!r})")
        self.store = store
        self.settings = store.settings
        self.batch_size = batch_size
        self.strict = strict
        self.events = events
        self.encoder = build_encoder(self.settings, store.vocabulary())
        self.extractor = build_extractor(self.settings)

    # -- helpers -----------------------------------------------------------------------------------

    def _position(self, frame: Frame) -> tuple[float, float]:
        if self.settings.position_kind == "frames":
            return float(frame.index), 0.0
        if frame.x is not None and frame.y is not None:
            self._frame_kind(frame, "xy")
            return float(frame.x), float(frame.y)
        if frame.lat is not None and frame.lon is not None:
            self._frame_kind(frame, "latlon")
            if self.origin is None:  # the first GPS position is the origin of the map's metric frame
                self.origin = self.pending_origin = (float(frame.lat), float(frame.lon))
            return geo.latlon_to_local(frame.lat, frame.lon, self.origin)
        raise BadFrameError(
            f"{frame.name}: no position (this map uses metric positions: "
            "give x,y or lat,lon in the manifest or --positions)"
        )

    def _frame_kind(self, frame: Frame, kind: str) -> None:
        """Refuse positions of the other kind than the map's: x,y metres of some local frame and
        lat/lon (made metres about the map's GPS origin) cannot be compared, so utility would be wrong."""
        if self.coordinates is None:
            self.coordinates = kind
        elif self.coordinates != kind:
            have, got = ("x,y", "lat/lon") if kind == "latlon" else ("lat/lon", "x,y")
            raise VprdbError(
                f"{frame.name}: {got} positions, but the map {self.store.target} holds {have} positions; "
                f"the two frames cannot be compared (give {have}, or ingest into another map)"
            )

    def _prepared(
        self, frames: Iterable[Frame], known: set[str], report: IngestReport
    ) -> Iterator[PreparedFrame]:
        for frame in frames:
            try:
                if frame.error:
                    raise BadFrameError(f"{frame.name}: {frame.error}")
                position = self._position(frame)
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
        """Ingest `frames` as (more of) `traverse`; the traverse is created with its first places, so a
        run that stores nothing leaves no empty traverse behind."""
        if not isinstance(traverse, str) or not traverse.strip():
            raise VprdbError(f"a traverse needs a name (got {traverse!r})")
        report = IngestReport()
        start = time.perf_counter()
        existing = self.store.traverse_id(traverse)
        known = self.store.known_sha256(existing) if existing is not None else set()
        t_load = time.perf_counter()
        state = self._switched(load_state(self.store))
        report.load_seconds = time.perf_counter() - t_load
        self.origin = self.store.geo_origin()
        self.pending_origin: tuple[float, float] | None = None
        self.coordinates = "latlon" if self.origin is not None else "xy" if state.n else None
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
        # A batch's transaction (its utility update, its rows, DuckDB's checkpoint as it closes) runs in
        # a thread of its own while the next batch goes through the networks; the next transaction
        # starts once it has ended, from the state it left. Only that thread writes meanwhile.
        committing: Future[MapUtilityState | SampledMapState] | None = None
        committed = 0
        with ThreadPoolExecutor(1) as writer:
            for batch in batches:
                feats = None
                if pending_feats is not None and offset < len(pending_feats):
                    feats = pending_feats[offset : offset + len(batch)]
                    offset += len(batch)
                descriptions = self._describe(batch, feats)
                locals_ = [self.extractor.extract(p.image) for p in batch]
                records = [
                    self._record(p, d, f) for p, d, f in zip(batch, descriptions, locals_, strict=True)
                ]
                if committing is not None:
                    state = self._committed(committing.result(), committed, report)
                origin, self.pending_origin = self.pending_origin, None
                committing = writer.submit(self._commit, state, records, (traverse, conditions), origin)
                committed = len(records)
            if committing is not None:
                self._committed(committing.result(), committed, report)
        report.seconds = time.perf_counter() - start
        return report

    def _commit(
        self,
        state: MapUtilityState | SampledMapState,
        records: list[PlaceRecord],
        traverse: tuple[str, str],
        origin: tuple[float, float] | None,
    ) -> MapUtilityState | SampledMapState:
        """One batch's transaction; the state it leaves."""
        try:
            state.commit(self.store, records, traverse, origin)
        except EngineMovedError:  # rolled back: the batch goes again under the map's engine now
            state = load_state(self.store)
            state.commit(self.store, records, traverse, origin)
        return state

    def _committed(
        self, state: MapUtilityState | SampledMapState, count: int, report: IngestReport
    ) -> MapUtilityState | SampledMapState:
        """Count a stored batch and say so; the state to go on with."""
        report.ingested += count
        self.events("batch", {"ingested": report.ingested, "places": state.n})
        return self._switched(state)

    def _switched(self, state: MapUtilityState | SampledMapState) -> MapUtilityState | SampledMapState:
        """The state to go on with: an exact map that reached its switch size moves to the estimator."""
        at = self.settings.utility_switch_at
        if not isinstance(state, MapUtilityState) or at is None or state.n < at:
            return state
        if self.store.utility_engine() != "sampled":  # another writer of the map may have moved it first
            switch_estimator(self.store, "sampled", f"reached {state.n} places (utility_switch_at={at})")
            self.events("estimator", {"engine": "sampled", "places": state.n})
        return SampledMapState.load(self.store)

    def _record(self, p: PreparedFrame, d: GlobalDescription, f: LocalFeatures) -> PlaceRecord:
        size = (self.settings.width, self.settings.height)
        return PlaceRecord(
            traverse_id=0,  # set by the transaction that stores it (which creates a new traverse)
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
            sample_rank=content_rank(p.sha256, self.settings.seed),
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


def load_state(store: MapStore) -> MapUtilityState | SampledMapState:
    """The in-memory utility state of the engine the map follows now."""
    if store.utility_engine() == "sampled":
        return SampledMapState.load(store)
    return MapUtilityState.load(store)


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
        s = store.settings
        with store.snapshot():  # the sums of the places read: one committed meanwhile is caught up later
            rows, (es_sum, _) = store.utility_rows(slice_kind=s.utility_distance), store.es_state()
        return cls(s, rows, es_sum)

    @property
    def n(self) -> int:
        return self.engine.n

    def _catch_up(self, rows) -> None:
        """Replay places other writers committed since we last looked, in commit (id) order.

        Writers are serialised by the map's write lock, so replaying them reproduces exactly the sums
        the database already holds; their updates are not written again.
        """
        slices = utility.distance_slices(rows.vlad, rows.residuals, self.settings.utility_distance)
        self.engine.add_many(slices, rows.presence, rows.positions)
        self.place_ids.extend(int(i) for i in rows.place_ids)

    def commit(
        self,
        store: MapStore,
        records: list[PlaceRecord],
        traverse: tuple[str, str] | None = None,
        origin: tuple[float, float] | None = None,
    ) -> None:
        """Store a batch of places and their utility updates in one transaction.

        `traverse` (name, conditions) is created in it when new, and the places are put in it; `origin`
        is the GPS origin the batch's positions were made metres about, stored if the map has none yet.
        """
        if not records:
            return
        kind = self.settings.utility_distance
        with store.writer() as w:
            prepare_batch(w, store, records, traverse, origin)
            if w.utility_engine() != "exact":
                raise EngineMovedError(
                    f"{store.target}: another writer moved the map to the sampled estimator; run again"
                )
            foreign = w.rows_after(self.place_ids[-1] if self.place_ids else 0, slice_kind=kind)
            if len(foreign.place_ids):
                self._catch_up(foreign)
            descriptions = [rec.description for rec in records]
            update = self.engine.add_many(
                utility.distance_slices(
                    np.stack([d.vlad for d in descriptions]),
                    np.stack([d.residuals for d in descriptions]),
                    kind,
                ),
                np.stack([d.presence for d in descriptions]),
                np.array([[rec.x, rec.y] for rec in records], float),
            )
            for rec, ps_sum, neg_count in zip(records, update.ps_sum, update.neg_count, strict=True):
                rec.ps_sum = ps_sum
                rec.neg_count = int(neg_count)
            ids = w.add_places(records)
            if update.touched.size:
                w.add_utility(
                    np.asarray(self.place_ids, np.int64)[update.touched], update.ps_delta, update.neg_delta
                )
            w.set_es(update.es_sum, self.n)
        self.place_ids.extend(ids)
