"""Ingest: frames -> decode -> encode_global -> extract_local -> utility update -> store.

Each batch of places is one transaction: its rows, the utility increments it causes to existing places
and the new ES sums are stored together or not at all.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from .. import geo, utility
from ..config import MapSettings
from ..errors import BadFrameError, VprdbError
from ..images import encode_jpeg
from ..sources import Frame
from ..store import MapStore, PlaceRecord
from ..types import GlobalDescription, LocalFeatures, keypoint_clusters
from .components import build_encoder, build_extractor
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
