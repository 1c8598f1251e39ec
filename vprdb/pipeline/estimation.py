"""The sampled utility estimator in a map: its ingest state, and moving a map between engines.

`SampledMapState` is the estimator's counterpart of `MapUtilityState`: it holds the places' ids,
positions (for the negatives of a new place), the map size each estimate was made at and the
reservoir, never a utility row of an old place; each batch reads the running sums from the map, the
slices of the places within 2P of the new ones and of the up to R stalest places it re-estimates, and
writes the new places, those places' rows, the sums and the ES sums. `switch_estimator` recomputes
the whole map under the other engine in one transaction and records the change in the map.
"""

from __future__ import annotations

import numpy as np

from .. import utility
from ..config import MapSettings
from ..errors import EngineMovedError, VprdbError
from ..store import MapStore, MapWriter, PlaceRecord
from ..types import GlobalDescription
from ..utility.estimator import ESTIMATORS, Moments, SampledUtility, batch_sampled, content_rank
from .batches import prepare_batch


def description_slices(settings: MapSettings, d: GlobalDescription) -> np.ndarray:
    """(K, D) distance slices of one place."""
    k = settings.num_clusters
    return utility.distance_slices(
        d.vlad.reshape(1, -1), d.residuals.reshape(1, k, -1), settings.utility_distance
    )[0]


class SampledMapState:
    """What an ingest under the sampled estimator keeps in memory: O(N) ids, positions and estimate
    sizes, the refresh queue, the reservoir."""

    def __init__(self, store: MapStore) -> None:
        self.settings = s = store.settings
        with store.snapshot():  # a place another writer commits between the two reads is caught up later
            index = store.place_index()
            reservoir = store.reservoir(index.place_ids, index.positions)
        self._ids = np.zeros(max(16, 2 * len(index.place_ids)), np.int64)
        self._ids[: len(index.place_ids)] = index.place_ids
        self.engine = SampledUtility(
            s.num_clusters,
            s.positive_radius,
            index.positions,
            Moments.empty(s.num_clusters, 0),
            reservoir,
            index.estimated_at,
            s.utility_refresh,
        )

    @classmethod
    def load(cls, store: MapStore) -> SampledMapState:
        return cls(store)

    @property
    def n(self) -> int:
        return self.engine.n

    @property
    def last_id(self) -> int:
        return int(self._ids[self.n - 1]) if self.n else 0

    def _append_ids(self, ids: np.ndarray) -> None:
        start = self.n - len(ids)
        while self._ids.shape[0] < self.n:
            self._ids = np.concatenate([self._ids, np.zeros_like(self._ids)])
        self._ids[start : self.n] = ids

    def _catch_up(self, w: MapWriter) -> None:
        """Places other writers committed meanwhile: their positions, the refreshes they made (the
        schedule is the map's, so it is followed here too), and the reservoir's newcomers."""
        foreign = w.place_index(self.last_id)
        if not len(foreign.place_ids):
            return
        admitted = [
            i
            for i, r in zip(foreign.place_ids, foreign.ranks, strict=True)
            if self.engine.reservoir.admits(r)
        ]
        slices = {}
        if admitted:
            got, cut = w.slices_of(admitted, self.settings.utility_distance)
            slices = dict(zip(got.tolist(), cut, strict=True))
        for pid, pos, rank in zip(foreign.place_ids, foreign.positions, foreign.ranks, strict=True):
            self.engine.append_foreign(pos)
            if int(pid) in slices:
                self.engine.reservoir.offer(int(rank), pos, slices[int(pid)])
        self._append_ids(foreign.place_ids)

    def commit(
        self,
        store: MapStore,
        records: list[PlaceRecord],
        traverse: tuple[str, str] | None = None,
        origin: tuple[float, float] | None = None,
    ) -> None:
        """Store a batch of places with their estimated utility, and the places the batch refreshed, in
        one transaction (see module doc)."""
        k = self.settings.num_clusters
        with store.writer() as w:
            prepare_batch(w, store, records, traverse, origin)
            if w.utility_engine() != "sampled":
                raise EngineMovedError(
                    f"{store.target}: another writer moved the map to the exact engine; run again"
                )
            self._catch_up(w)
            values, pairs = w.moments()
            es_sum, _ = w.es_state()
            stored = self.n
            if values is not None:  # the map's sums, whoever wrote last
                self.engine.moments = Moments.from_array(values, k, stored, pairs)
            batch = _Batch(self.engine, w, self._ids[:stored], self.settings, len(records))
            refreshed: dict[int, tuple[np.ndarray, int, int]] = {}  # row -> (ps_sum, m, map size)
            for rec in records:
                x = description_slices(self.settings, rec.description)
                if self.engine.moments.s1.shape[1] != x.shape[1]:  # the map's first place
                    self.engine.moments = Moments.empty(k, x.shape[1])
                pos = np.array([rec.x, rec.y], float)
                near = batch.slices(self.engine.near(pos))
                if rec.sample_rank is None:
                    rec.sample_rank = content_rank(rec.sha256, self.settings.seed)
                ps, m, due = self.engine.add(rec.sample_rank, x, rec.description.presence, pos, near)
                ps = np.nan_to_num(ps, nan=0.0)
                rec.ps_sum, rec.neg_count, rec.estimated_at = ps * m, int(m), self.n
                es_sum = es_sum + 2 * m * ps  # the pairs it adds, both ways (module doc of the estimator)
                batch.append(x, rec.description.presence)
                for row in due:
                    near = batch.slices(self.engine.near(self.engine.positions[row]))
                    fresh, m = self.engine.estimate(row, *batch.place(row), near)
                    refreshed[int(row)] = (np.nan_to_num(fresh, nan=0.0) * m, int(m), self.n)
            for row, (ps_sum, m, size) in refreshed.items():
                if row >= stored:  # a place of this batch, not stored yet
                    rec = records[row - stored]
                    rec.ps_sum, rec.neg_count, rec.estimated_at = ps_sum, m, size
            ids = w.add_places(records)
            self._append_ids(np.asarray(ids, np.int64))
            old = sorted(r for r in refreshed if r < stored)
            if old:
                ps_sum, m, size = (np.array([refreshed[r][j] for r in old]) for j in range(3))
                w.set_estimates(self._ids[old], ps_sum, m, size)
            w.set_es(es_sum, self.n)
            w.set_moments(self.engine.moments.to_array(), self.engine.moments.negative_pairs)


class _Batch:
    """The slices (and presence) of the engine's rows during a commit: this batch's own from memory,
    stored places (rows of `ids`) read from the map once each, the places the batch will refresh and
    their neighbours up front, in two queries."""

    def __init__(
        self, engine: SampledUtility, w: MapWriter, ids: np.ndarray, settings: MapSettings, size: int
    ) -> None:
        self._w, self._ids, self._stored = w, ids, len(ids)
        self._kind, self._k = settings.utility_distance, settings.num_clusters
        self._new: list[tuple[np.ndarray, np.ndarray]] = []
        self._slices: dict[int, np.ndarray] = {}
        self._presence: dict[int, np.ndarray] = {}
        ahead = engine.queue.front(engine.refresh * size)  # what the batch refreshes, mostly
        self._read_places(ahead)
        if len(ahead):
            self._read_slices(np.concatenate([engine.near(engine.positions[r]) for r in ahead]))

    def append(self, slices: np.ndarray, presence: np.ndarray) -> None:
        self._new.append((slices, np.asarray(presence, bool)))

    def _read_places(self, rows: np.ndarray) -> None:
        need = sorted({int(r) for r in rows if r < self._stored} - set(self._presence))
        if need:  # ascending rows hold ascending ids: the read's id order is theirs
            got = self._w.rows_of(self._ids[need])
            cut = utility.distance_slices(got.vlad, got.residuals, self._kind)
            self._slices.update(zip(need, cut, strict=True))
            self._presence.update(zip(need, got.presence, strict=True))

    def _read_slices(self, rows: np.ndarray) -> None:
        need = sorted({int(r) for r in rows if r < self._stored} - set(self._slices))
        if need:
            _, cut = self._w.slices_of(self._ids[need], self._kind)
            self._slices.update(zip(need, cut, strict=True))

    def slices(self, rows: np.ndarray) -> np.ndarray:
        """(T, K, D) slices of the rows, in their order."""
        self._read_slices(rows)
        out = [self._new[r - self._stored][0] if r >= self._stored else self._slices[int(r)] for r in rows]
        return np.stack(out) if out else np.zeros((0, self._k, 0))

    def place(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        """(slices (K, D), presence (K,)) of one row."""
        if row >= self._stored:
            return self._new[row - self._stored]
        self._read_places(np.array([row]))
        return self._slices[int(row)], self._presence[int(row)]


def switch_estimator(store: MapStore, estimator: str, reason: str, samples: int | None = None) -> dict:
    """Recompute the map's utility under `estimator` ("exact" or "sampled") and record the change.

    Asked for the estimator it already follows, a sampled map re-estimates every place against the map
    as it is now (what each place's estimate was made against drifts as the map grows).
    One transaction: every place keeps its rows; only the sums change. Reads every place's slices once
    (N x 14 kB); the exact engine's recompute is O(N^2 K D), the estimator's O(N (samples + near) K D).
    """
    s = store.settings
    if estimator not in ESTIMATORS:
        raise VprdbError(f"unknown utility estimator {estimator!r}; choose exact or sampled")
    if samples is not None and estimator != "sampled":
        raise VprdbError("a reservoir size (--samples) is a setting of the sampled estimator only")
    with store.writer() as w:
        if samples is not None:
            s = w.set_utility_samples(samples)
        current = w.utility_engine()
        if current == estimator == "exact":  # a sampled map asked again re-estimates every place
            return {"changed": False, "engine": current, "places": store.place_count()}
        missing, digests = w.unranked_places()
        w.set_sample_ranks(missing, [content_rank(d, s.seed) for d in digests])
        rows = w.rows_after(0)
        index = w.place_index()
        slices = utility.distance_slices(rows.vlad, rows.residuals, s.utility_distance)
        n = len(rows)
        if estimator == "sampled":
            sampled = batch_sampled(
                index.place_ids,
                index.ranks,
                slices,
                rows.presence,
                rows.positions,
                s.positive_radius,
                s.utility_samples,
            )
            state, moments = sampled.state, sampled.moments
        else:
            state = utility.batch_utility(slices, rows.presence, rows.positions, s.positive_radius)
            moments = None
        ps_delta = state.ps_sum - rows.ps_sum
        neg_delta = state.neg_count - rows.neg_count
        changed = (ps_delta != 0).any(1) | (neg_delta != 0)
        w.add_utility(rows.place_ids[changed], ps_delta[changed], neg_delta[changed])
        w.set_es(state.es_sum, n)
        w.set_moments(
            None if moments is None else moments.to_array(),
            None if moments is None else moments.negative_pairs,
        )
        w.set_estimated_at(n if estimator == "sampled" else None)
        w.set_utility_engine(
            estimator,
            {
                "places": n,
                "reason": reason,
                "from": current,
                "samples": s.utility_samples,
                "refresh": s.utility_refresh,
            },
        )
    store.reload_settings()
    return {"changed": True, "engine": estimator, "from": current, "places": n}
