"""Query: frame -> decode -> encode_global -> retrieve top C -> load kept keypoints -> match -> rerank.

The map is opened read-only; its utility is read once into a `UtilityView`, so the hot path reads only
the kept keypoints of candidates not already in memory (and on a map under the sampled estimator the
slices of new candidates and their neighbours, whose PS values are estimated when first retrieved).
"""

from __future__ import annotations

import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from threadpoolctl import threadpool_limits

from .. import scoring
from ..config import SOFT_CUTS, QuerySettings
from ..errors import BadFrameError, VprdbError
from ..models import Matcher
from ..sources import Frame
from ..store import MapStore
from ..types import GlobalDescription, LocalFeatures, MatchResult
from ..utility import TraverseCover, keypoint_weights, weighted_inliers
from .calibration import query_calibration
from .components import build_encoder, build_extractor, build_matcher
from .frames import prepare_frame

T = TypeVar("T")


@dataclass
class Candidate:
    """One shortlisted place after verification.

    score: what the ranking sorts by (the query's `scoring`); paper_score: evidence / (n_q + n_ref), the
    scale-free evidence the sequence filter consumes whatever the ranking; fused: the fused score, which
    the answer's confidence is read from whatever the ranking; evidence: the inlier count the scores
    use, the inliers themselves (when not given) or, under a soft mode, their utility-weighted sum.
    """

    place_id: int
    global_distance: float
    score: float = 0.0
    inliers: int = 0
    kept_keypoints: int = 0
    paper_score: float = 0.0
    fused: float = 0.0
    evidence: float | None = None

    def __post_init__(self) -> None:
        if self.evidence is None:  # a candidate built from its inliers alone ranks by them
            self.evidence = float(self.inliers)


@dataclass
class QueryResult:
    candidates: list[Candidate]  # reranked: best first
    query_keypoints: int
    timings_ms: dict[str, float]
    confidence: float = 0.0  # in [0, 1]: how likely the best candidate is right
    features: LocalFeatures | None = None
    matches: dict[int, MatchResult] | None = None  # place_id -> MatchResult (for the viewer)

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
        # the index before the view: a place another writer commits between the two reads is then in the
        # view only, never retrieved without a utility row (reading both in one snapshot would hold a
        # DuckDB file, and keep other writers out, for the whole start-up)
        self.index = store.global_index()
        self.view = store.utility_view()
        self.cover = TraverseCover(self.view.positions, self.view.traverse_ids, self.settings.positive_radius)
        self.calibration = query_calibration(store, self.matcher, self.view)
        self.size = (self.settings.width, self.settings.height)
        self.traverse_names = {t.id: t.name for t in store.traverses()}
        self.cache = KeptKeypointCache(store, self.kept_clusters, query.cache_places)
        self._pool = ThreadPoolExecutor(max(1, query.threads))
        # Every read of a frame's candidates runs in this one thread, a step ahead of the matching (see
        # `StepReads`); one thread keeps the cache and the view's estimates to one reader at a time.
        self._reader = ThreadPoolExecutor(1)
        # The pool verifies one candidate per thread; each mutual-NN product then ran OpenBLAS's own
        # threads on top (numpy's and OpenCV's copies), oversubscribing the cores: single-threaded BLAS
        # took a GardensPoint stream from 3.0 to 4.1 frames/s with USAC (RANSAC 1.42 -> 1.75).
        self._blas = threadpool_limits(1, user_api="blas") if query.threads > 1 else None

    def kept_clusters(self, place_id: int) -> np.ndarray:
        """(K,) bool: the clusters of a place whose keypoints this query's mode keeps (computed when asked:
        a map of a million places never holds all its masks)."""
        q = self.query
        return self.view.kept(self.view.row[place_id], q.mode, q.top_x, q.clusters)[0]

    def reference_weights(
        self, refs: dict[int, tuple[LocalFeatures, np.ndarray]]
    ) -> dict[int, np.ndarray] | None:
        """Each place's per-keypoint inlier weights under this query's soft mode; None for a hard mode."""
        if self.query.mode not in SOFT_CUTS:
            return None
        weights = self.view.weights(self.view.row.rows(list(refs)), self.query.mode, self.query.soft_power)
        return {
            p: keypoint_weights(w, clusters)
            for (p, (_, clusters)), w in zip(refs.items(), weights, strict=True)
        }

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        self._reader.shutdown(wait=True)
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
        """(place ids, global distances) of the nearest places, nearest first: `top_c` of them, or by
        default C for each traverse that sees the places of the first C (`TraverseCover`).

        Each traverse of a route is a condition the map has seen of its places. One budget of C split
        it between the copies of the route: a map of day_left + day_right answered GardensPoint's night
        frames worse than day_right alone (91.5 against 93.5 Recall@1). C for each copy lets each bring
        as many candidates as its own map would; C for every traverse of the map would make a map of
        many drives down other streets verify C for each of them.
        """
        if top_c is not None:
            ids, dists = self.index.search(description.vlad, top_c)
            return ids[0], dists[0]
        c = self.query.top_c
        ids, dists = self.index.search(description.vlad, c)
        copies = self.cover.most(self.view.row[int(p)] for p in ids[0])
        if copies > 1:
            ids, dists = self.index.search(description.vlad, c * copies)
        return ids[0], dists[0]

    def match(
        self,
        features: LocalFeatures,
        ids: np.ndarray,
        refs: dict[int, LocalFeatures],
        matcher: Matcher | None = None,
    ) -> list[MatchResult]:
        """Match against each candidate's kept keypoints, in parallel.

        `matcher` replaces the localizer's own for this call (evaluation compares several on one shortlist).
        """
        matcher = matcher or self.matcher
        return list(self._pool.map(lambda i: matcher.match(features, refs[int(i)], self.size), ids))

    def candidates(
        self,
        features: LocalFeatures,
        ids: np.ndarray,
        dists: np.ndarray,
        refs: dict[int, LocalFeatures],
        results: list[MatchResult],
        weights: dict[int, np.ndarray] | None = None,
    ) -> list[Candidate]:
        """The verified shortlist; the paper's score: evidence / (n_q + n_ref), where evidence is the
        inlier count, or with `weights` (place id -> (n_ref,) per reference keypoint) their weighted sum."""
        inliers = np.array([r.num_inliers for r in results], np.int64)
        evidence = inliers.astype(np.float64)
        if weights is not None:
            evidence = np.array(
                [weighted_inliers(r, weights[int(i)]) for i, r in zip(ids, results, strict=True)]
            )
        n_ref = np.array([len(refs[int(i)]) for i in ids], np.int64)
        paper = scoring.paper_score(evidence, len(features), n_ref)
        return [
            Candidate(int(i), float(d), float(p), int(k), int(n), float(p), evidence=float(e))
            for i, d, p, k, n, e in zip(ids, dists, paper, inliers, n_ref, evidence, strict=True)
        ]

    def verify(
        self,
        features: LocalFeatures,
        ids: np.ndarray,
        dists: np.ndarray,
        refs: dict[int, LocalFeatures],
        matcher: Matcher | None = None,
        weights: dict[int, np.ndarray] | None = None,
    ) -> tuple[list[Candidate], list[MatchResult]]:
        """`match`, then `candidates`: the verified shortlist in retrieval order and its matches."""
        results = self.match(features, ids, refs, matcher)
        return self.candidates(features, ids, dists, refs, results, weights), results

    def stops_early(self, plausible: object = None) -> bool:
        """Whether a single frame's verification stops at a decisive candidate (`QuerySettings.decisive_z`):
        under the fused ranking only, and not when the sequence filter has chosen what to verify."""
        return plausible is None and self.query.decisive_z is not None and self.query.scoring == "fused"

    def verified_count(self, candidates: list[Candidate]) -> int:
        """How many of a shortlist verified in full (retrieval order) the decisive stop would have
        verified: what `localize` does, for evaluation, which verifies every candidate."""
        if not self.stops_early():
            return len(candidates)
        return scoring.verified_count(
            np.array([c.inliers for c in candidates]),
            self.calibration,
            np.array([c.kept_keypoints for c in candidates]),
            float(self.query.decisive_z),
            self.query.min_verified,
            self.query.threads,
        )

    def references(self, ids: np.ndarray) -> tuple[dict[int, LocalFeatures], dict[int, np.ndarray] | None]:
        """The kept keypoints of these candidates (the cache's, the rest read in one go) and, under a
        soft mode, their per-keypoint inlier weights."""
        with self.store.hold():  # the reads share one connection
            self.view.ps_of(self.view.row.rows(ids))  # a sampled map's new candidates, in one batch
            entries = self.cache.entries([int(i) for i in ids])
        return {p: feats for p, (feats, _) in entries.items()}, self.reference_weights(entries)

    def verify_steps(
        self, features: LocalFeatures, ids: np.ndarray, dists: np.ndarray, reads: StepReads, stop: bool
    ) -> tuple[list[Candidate], list[MatchResult], list[Candidate]]:
        """`verify` in the order of `ids` (nearest first where it may `stop`), step by step as `reads`
        delivers them.

        With `stop` (the steps of `scoring.verification_steps`: the first `min_verified`, then `threads`
        at a time) it ends at the first step where a candidate is decisive (`scoring.is_decisive`), and
        only the steps verified are read: on a large map most candidates are new to the cache, and each
        costs a read of its keypoints (and, under the sampled estimator, of its slices). Returns the
        verified candidates, their matches and the candidates left unverified (see
        `unverified_stand_ins`).
        """
        refs: dict[int, LocalFeatures] = {}
        weights: dict[int, np.ndarray] | None = None
        results: list[MatchResult] = []
        for step in reads.steps:
            got, got_weights = reads.take()
            refs.update(got)
            if got_weights is not None:
                weights = (weights or {}) | got_weights
            results += self.match(features, step, refs)
            if stop:
                inliers = np.array([r.num_inliers for r in results])
                n_ref = np.array([len(refs[int(i)]) for i in ids[: len(results)]])
                if scoring.is_decisive(inliers, self.calibration, n_ref, float(self.query.decisive_z)):
                    break
        count = len(results)
        verified = self.candidates(features, ids[:count], dists[:count], refs, results, weights)
        rest = [Candidate(int(i), float(d)) for i, d in zip(ids[count:], dists[count:], strict=True)]
        return verified, results, self.unverified_stand_ins(verified, rest)

    def unverified_stand_ins(self, verified: list[Candidate], rest: list[Candidate]) -> list[Candidate]:
        """Copies of the candidates a stop left unverified, each with the chance inliers of the verified
        ones' keypoints and their median kept keypoints (the query never reads the keypoints of those it
        does not verify): they stay in the shortlist's statistics (its median and spread describe wrong
        places, and most unverified candidates are wrong) but never in the answer."""
        kept = np.array([c.kept_keypoints for c in verified])
        chance = scoring.chance_inliers(self.calibration, kept)
        typical = round(float(np.median(kept))) if len(kept) else 0
        return [
            Candidate(c.place_id, c.global_distance, kept_keypoints=typical, evidence=chance) for c in rest
        ]

    def rank(self, candidates: list[Candidate], unverified: Sequence[Candidate] = ()) -> list[Candidate]:
        """Score a verified shortlist (in retrieval order) by the query's scoring; best first.

        `unverified`: stand-ins of the shortlist's candidates a stop left unverified, which count in the
        fused score's shortlist statistics only. Ties keep the global retrieval order.
        """
        if candidates:
            pool = [*candidates, *unverified]
            fused = scoring.fused_score(
                np.array([c.evidence for c in pool]),
                np.array([c.global_distance for c in pool]),
                self.calibration,
                n_ref=np.array([c.kept_keypoints for c in pool]),
            )[: len(candidates)]
            for c, value in zip(candidates, fused, strict=True):
                c.fused = float(value)
                if self.query.scoring == "fused":
                    c.score = c.fused
        order = scoring.rank_order(np.array([c.score for c in candidates]))
        return [candidates[j] for j in order]

    def confidence(self, ranked: list[Candidate]) -> float:
        """In [0, 1]: how likely the top of a ranked shortlist is the right place (0 for no candidate)."""
        if not ranked:
            return 0.0
        n_ref = np.array([c.kept_keypoints for c in ranked])
        return scoring.answer_confidence(ranked[0].fused, ranked[0].evidence, self.calibration, n_ref=n_ref)

    def rematch(self, image: np.ndarray, place_id: int) -> tuple[LocalFeatures, MatchResult]:
        """The query's keypoints and their matches with one place's kept keypoints (what the view draws)."""
        features = self.extractor.extract(image)
        reference = self.cache.get([place_id])[place_id]
        return features, self.matcher.match(features, reference, self.size)

    def localize(
        self,
        image: np.ndarray,
        *,
        decode_ms: float = 0.0,
        keep_matches: bool = False,
        plausible: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> QueryResult:
        """Answer one working-size image.

        `plausible` maps the shortlist's place ids (C,) to a mask (C,) of those worth verifying (the
        sequence filter's prior, see `TrajectoryTracker.plausible`); the others are left out of the answer.
        Without it, verification stops at a decisive candidate (`stops_early`) and the candidates left
        unverified are left out the same way.
        """
        t0 = time.perf_counter()
        description = self.encoder.encode(image[None])[0]
        t1 = time.perf_counter()
        ids, dists = self.shortlist(description)
        t_track = time.perf_counter()
        if plausible is not None:
            keep = plausible(ids)
            ids, dists = ids[keep], dists[keep]
        order = np.argsort(dists, kind="stable")
        ids, dists = ids[order], dists[order]
        stops = self.stops_early(plausible)
        q = self.query
        if stops:
            counts = list(scoring.verification_steps(len(ids), q.min_verified, q.threads))
            verify_order = np.arange(len(ids))
        else:
            # Every candidate is verified: those in memory go first, so that matching them hides the
            # reads of the rest (on a map larger than the page cache a new candidate waits on the disk),
            # and the rest in two steps, each read while the steps before it are matched. No read of
            # this frame has started, so the cache can be asked here.
            in_memory = np.array([int(i) in self.cache for i in ids], bool)
            verify_order = np.argsort(~in_memory, kind="stable")
            ids, dists = ids[verify_order], dists[verify_order]
            first = int(in_memory.sum())
            counts = sorted({first, first + min(q.min_verified, len(ids) - first), len(ids)} - {0})
        t2 = time.perf_counter()
        # the first step's keypoints are read while the local network runs
        steps = np.split(ids, counts[:-1]) if counts else []
        reads = StepReads(self._reader, self.references, steps, ahead=not stops)
        try:
            features = self.extractor.extract(image)
            t3 = time.perf_counter()
            candidates, results, unverified = self.verify_steps(features, ids, dists, reads, stops)
        finally:
            reads.settle()
        back = np.argsort(verify_order[: len(candidates)])  # to retrieval order, in which ties are ranked
        candidates, results = [candidates[j] for j in back], [results[j] for j in back]
        ids = np.array([c.place_id for c in candidates], np.int64)
        load_ms = reads.waited_s * 1e3
        t4 = time.perf_counter()
        ranked = self.rank(candidates, unverified)
        t5 = time.perf_counter()
        timings = {
            "decode": decode_ms,
            "global": (t1 - t0) * 1e3,
            "local": (t3 - t2) * 1e3,
            "retrieve": (t_track - t1) * 1e3,
            "track": (t2 - t_track) * 1e3,  # the sequence filter's motion prior, what it finds plausible
            "load": load_ms,
            "match": (t4 - t3) * 1e3 - load_ms,
            "score": (t5 - t4) * 1e3,
            "total": decode_ms + (t5 - t0) * 1e3,
        }
        matches = {int(i): r for i, r in zip(ids, results, strict=True)} if keep_matches else None
        return QueryResult(
            ranked,
            len(features),
            timings,
            self.confidence(ranked),
            features if keep_matches else None,
            matches,
        )


class StepReads:
    """A frame's candidates read step by step in the localizer's read thread, ahead of the matching
    where the step will be verified for certain.

    The first step is always verified: it is read while the local network runs. With `ahead` (every
    step will be verified) the steps are read back to back from the start, each while the ones before
    it are matched; without, a step is read when it is taken, so a decisive stop never reads a
    candidate it does not verify. A read waits on the disk where a map outgrows the page cache (a
    million places), and DuckDB and OpenCV both release the GIL meanwhile.
    """

    def __init__(
        self,
        reader: ThreadPoolExecutor,
        read: Callable[[np.ndarray], T],
        steps: list[np.ndarray],
        ahead: bool,
    ) -> None:
        self.steps = steps
        self.waited_s = 0.0  # time spent waiting for reads: what the overlap did not hide
        self._reader, self._read = reader, read
        self._next = 0
        self._pending: deque[Future[T]] = deque()
        for _ in steps if ahead else steps[:1]:
            self._start_next()

    def _start_next(self) -> None:
        if self._next < len(self.steps):
            self._pending.append(self._reader.submit(self._read, self.steps[self._next]))
            self._next += 1

    def take(self) -> T:
        """The next step's reads (a read's error is raised here)."""
        if not self._pending:
            self._start_next()
        if not self._pending:
            raise IndexError("no step left to read")
        pending = self._pending.popleft()
        t0 = time.perf_counter()
        try:
            return pending.result()
        finally:
            self.waited_s += time.perf_counter() - t0

    def settle(self) -> None:
        """Wait for the reads still queued or running (a frame whose verification failed midway), so
        that the map, the cache and the view have no reader left once the frame is done; their results
        and errors are dropped (their steps are not verified)."""
        running = [p for p in self._pending if not p.cancel()]
        wait(running)
        self._pending.clear()


class KeptKeypointCache:
    """The kept keypoints of recently retrieved places, least recently used evicted first.

    Consecutive frames of a stream retrieve mostly the same places, so most candidates are served from
    memory and the map is read (one query for all misses) only for the new ones.
    """

    def __init__(self, store: MapStore, kept: Callable[[int], np.ndarray], capacity: int) -> None:
        self.store = store
        self.kept = kept  # place id -> (K,) kept clusters
        self.capacity = max(0, capacity)
        self._items: OrderedDict[int, tuple[LocalFeatures, np.ndarray]] = OrderedDict()

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, place_id: int) -> bool:
        return place_id in self._items

    def get(self, place_ids: list[int]) -> dict[int, LocalFeatures]:
        """Each place's kept keypoints."""
        return {p: feats for p, (feats, _) in self.entries(place_ids).items()}

    def entries(self, place_ids: list[int]) -> dict[int, tuple[LocalFeatures, np.ndarray]]:
        """Each place's kept keypoints and their clusters (N,)."""
        missing = [p for p in place_ids if p not in self._items]
        loaded = {}
        if missing:
            loaded = self.store.keypoints(missing, {p: self.kept(p) for p in missing})
        out = {p: loaded[p] if p in loaded else self._items[p] for p in place_ids}
        for p in place_ids:
            self._items[p] = out[p]
            self._items.move_to_end(p)
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)
        return out


def localize_frames(
    localizer: Localizer,
    frames: Iterable[Frame],
    keep_matches: bool = False,
    plausible: Callable[[np.ndarray], np.ndarray] | None = None,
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
        result = localizer.localize(
            image, decode_ms=decode_ms, keep_matches=keep_matches, plausible=plausible
        )
        yield frame, result, None
