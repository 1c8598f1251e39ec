"""The sampled utility estimator: bounded cost per place, for maps too large for the exact engine.

The exact PS of cluster K at place a is the mean of d = ||s_a - s_n|| over all of a's negatives n, and
every new place changes it for every place it is a negative of (O(N) work and writes per insert). The
estimator instead measures d against a fixed-size sample of the map and corrects the sample mean with
a control variate whose mean over *all* negatives is known exactly from running sums:

    u = d^2 = ||s_a||^2 + ||s_n||^2 - 2 s_a . s_n,  its mean over the negatives
    u_bar = ||s_a||^2 + (rho - 2 s_a . mu) / m

(mu, rho: the sums of s_n and ||s_n||^2 over a's m negatives = the map's running sums minus those of the
places within 2P of a), and

    PS(a, K) ~ mean_S(d) - (mean_S(u) - u_bar) / (2 sqrt(u_bar))

the first-order correction of sqrt around u_bar. The sample S is the reservoir: the `size` places of the
map with the smallest seeded hash of their content (sha256), those within 2P of a left out. It depends
on the map's content, not on the order places came in; on a map of at most `size` places it holds every
negative and the estimate is the exact mean.

Refresh. A place's estimate is made against the map as it is then, and goes stale as the map grows. Each
place records the map's size t (itself counted) when it was last estimated; after each new place (map
size N) the estimator re-estimates against today's map the R places (`refresh`) of smallest (t, row)
with t < N, and they take t = N, as does the new place. The order is a queue (keys only grow), so for
R >= 1:

    every place's t >= (R N + 1) / (R + 1): its estimate has seen all but (N - 1) / (R + 1) of the map.

Proof: when a place takes t, at most t - 1 places lie ahead of it. Each later step moves the R in front
behind it (the new place also goes behind), so it is in front, and refreshed, within floor((t-1)/R) + 1
steps; until then N <= t + (t - 1) / R, i.e. t >= (R N + 1) / (R + 1). Each place is refreshed about
log(N / t0) / log(1 + 1/R) times as the map grows from t0 to N. An insert costs (1 + R) estimates,
O((1 + R) size K D) plus (1 + R) grid look-ups of the places within 2P (`neighbours.py`), and writes
the rows of at most 1 + R places, never more whatever N. The schedule depends only on the map's order
of commits, so it is replayed exactly.

ES: the exact ES sum of K is the sum over ordered negative pairs (a, n) of d(a, n). A new place x adds
the pairs to its m negatives, both ways: 2 m PS(x, K), with PS(x) estimated against the map as it is
then, which is exactly what those pairs hold. The estimator keeps that sum (a refresh changes no pair);
moving a map to the estimator starts it from the sum over places of m(a) PS(a, K).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..errors import VprdbError
from .neighbours import NearIndex
from .sums import UtilityState, negative_mask

ESTIMATORS = ("exact", "sampled")
DEFAULT_SAMPLES = 1024
_BLOCK = 128  # places estimated together against the reservoir


def content_rank(sha256: str, seed: int = 0) -> int:
    """The place's seeded position in the reservoir order: a signed 64-bit hash of its content digest."""
    digest = hashlib.blake2b(f"{seed}:{sha256}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little", signed=True)


@dataclass
class Moments:
    """Running sums over every place of the map: (K, D) slices, (K,) squared norms, counts."""

    s1: np.ndarray  # (K, D) float64, sum of slices
    r1: np.ndarray  # (K,) float64, sum of squared slice norms
    n: int  # places summed
    negative_pairs: int  # ordered (place, negative) pairs of the map, exact

    @classmethod
    def empty(cls, k: int, d: int) -> Moments:
        return cls(np.zeros((k, d)), np.zeros(k), 0, 0)

    @classmethod
    def of(cls, slices: np.ndarray, negative_pairs: int) -> Moments:
        slices = np.asarray(slices, np.float64)
        return cls(slices.sum(0), (slices**2).sum((0, 2)), len(slices), int(negative_pairs))

    def to_array(self) -> np.ndarray:
        """One float64 vector (s1, r1) for storage; the counts are stored beside it."""
        return np.concatenate([self.s1.ravel(), self.r1])

    @classmethod
    def from_array(cls, values: np.ndarray, k: int, n: int, negative_pairs: int) -> Moments:
        values = np.asarray(values, np.float64)
        if values.size % k or values.size < 2 * k:
            raise ValueError(f"utility moments hold {values.size} values, not a multiple of K={k}")
        d = values.size // k - 1
        return cls(values[: k * d].reshape(k, d).copy(), values[k * d :].copy(), int(n), int(negative_pairs))


def estimate_ps(
    x: np.ndarray,
    presence: np.ndarray,
    neg_sum: np.ndarray,
    neg_sq: np.ndarray,
    m: np.ndarray,
    sample: np.ndarray,
    in_sample: np.ndarray,
    sample_sq: np.ndarray | None = None,
) -> np.ndarray:
    """(B, K) estimated PS values (mean distance to the negatives); 0 for absent clusters, nan for m = 0.

    x: (B, K, D) the places' slices; neg_sum (B, K, D), neg_sq (B, K): sums over each place's negatives;
    m (B,): their counts; sample (S, K, D): the reservoir; in_sample (B, S) bool: members that are
    negatives of the place; sample_sq (S, K): the sample's squared norms, when known.
    """
    x = np.asarray(x, np.float64)
    sample = np.asarray(sample, np.float64)
    m = np.asarray(m, np.float64)
    x_sq = (x**2).sum(-1)  # (B, K)
    with np.errstate(invalid="ignore", divide="ignore"):
        u_bar = x_sq + (neg_sq - 2.0 * (x * neg_sum).sum(-1)) / m[:, None]
    u_bar = np.maximum(u_bar, 0.0)
    out = np.sqrt(u_bar)  # Jensen's bound: what a place with no sampled negative gets
    counts = in_sample.sum(1)
    if sample.shape[0] and counts.any():
        # one matrix product a cluster: (K, B, D) @ (K, D, S), 4-12x the einsum at B = 8-128
        dots = np.matmul(x.transpose(1, 0, 2), sample.transpose(1, 2, 0)).transpose(1, 2, 0)
        if sample_sq is None:
            sample_sq = (sample**2).sum(-1)
        u = np.maximum(x_sq[:, None, :] + sample_sq[None] - 2.0 * dots, 0.0)  # (B, S, K)
        w = in_sample[..., None]
        has = counts > 0
        mean_d = (np.sqrt(u) * w).sum(1)[has] / counts[has, None]
        mean_u = (u * w).sum(1)[has] / counts[has, None]
        root = np.sqrt(u_bar[has])
        with np.errstate(invalid="ignore", divide="ignore"):
            corrected = mean_d - np.where(root > 0, (mean_u - u_bar[has]) / (2.0 * root), 0.0)
        out[has] = np.maximum(corrected, 0.0)
    out = np.where(m[:, None] > 0, out, np.nan)
    return np.where(np.asarray(presence, bool), out, 0.0)


class Reservoir:
    """The `size` places with the smallest content rank, their slices in memory (size x K x D)."""

    def __init__(self, size: int) -> None:
        if not isinstance(size, int) or size < 1:
            raise VprdbError(f"utility samples must be an integer >= 1 (got {size!r})")
        self.size = size
        self.ranks = np.zeros(0, np.int64)
        self.positions = np.zeros((0, 2))
        self.slices: np.ndarray | None = None
        self._sq: tuple[np.ndarray, np.ndarray] | None = None  # (slices, their squared norms)

    def admits(self, rank: int) -> bool:
        return len(self.ranks) < self.size or rank < int(self.ranks.max())

    def offer(self, rank: int, position: np.ndarray, slices: np.ndarray) -> None:
        """Take the place in if its rank is among the `size` smallest (the largest then leaves)."""
        if not self.admits(rank):
            return
        slices = np.asarray(slices, np.float64)[None]
        if self.slices is None or not len(self.slices):  # the first: gives the shape (K, D)
            self.slices = np.zeros((0, *slices.shape[1:]))
        self.ranks = np.append(self.ranks, rank)
        self.positions = np.vstack([self.positions, np.asarray(position, np.float64).reshape(1, 2)])
        self.slices = np.concatenate([self.slices, slices])
        if len(self.ranks) > self.size:
            keep = np.argsort(self.ranks, kind="stable")[: self.size]
            keep.sort()
            self.ranks = self.ranks[keep]
            self.positions, self.slices = self.positions[keep], self.slices[keep]

    def sample_mask(self, positions: np.ndarray, radius: float) -> np.ndarray:
        """(B, S) bool: members that are negatives of each position."""
        return negative_mask(positions, self.positions, radius)

    def sample(self, k: int, d: int) -> np.ndarray:
        return np.zeros((0, k, d)) if self.slices is None else self.slices

    def sample_sq(self, k: int) -> np.ndarray:
        """(S, K) squared norms of the sample, kept until the sample changes (half of an estimate's
        work at M = 1024 otherwise)."""
        if self.slices is None:
            return np.zeros((0, k))
        if self._sq is None or self._sq[0] is not self.slices:
            self._sq = (self.slices, (self.slices**2).sum(-1))
        return self._sq[1]


def reservoir_of(
    ids: np.ndarray, ranks: np.ndarray, positions: np.ndarray, slices: np.ndarray, size: int
) -> Reservoir:
    """The reservoir of a whole map (ties of rank broken by place id)."""
    res = Reservoir(size)
    chosen = np.lexsort((ids, ranks))[:size]
    chosen.sort()
    res.ranks = np.asarray(ranks, np.int64)[chosen]
    res.positions = np.asarray(positions, np.float64)[chosen]
    res.slices = np.asarray(slices, np.float64)[chosen]
    return res


@dataclass
class SampledState:
    """What a map under the estimator stores: the UtilityState columns, the moments, and for each place
    the map size its estimate was made at."""

    state: UtilityState  # ps_sum = m * PS estimate, neg_count = m, es_sum = estimated pair sums (ES)
    moments: Moments
    estimated_at: np.ndarray  # (N,) int64


def batch_sampled(
    ids: np.ndarray,
    ranks: np.ndarray,
    slices: np.ndarray,
    presence: np.ndarray,
    positions: np.ndarray,
    radius: float,
    size: int,
) -> SampledState:
    """The estimator over a whole map at once (moving a map to it, checking one); O(N (size + near) K D)."""
    slices = np.asarray(slices, np.float64)
    presence = np.asarray(presence, bool)
    positions = np.asarray(positions, np.float64)
    n, k, d = slices.shape
    res = reservoir_of(ids, ranks, positions, slices, size)
    total = Moments.of(slices, 0)
    sq = (slices**2).sum(-1)
    ps_mean = np.zeros((n, k))
    neg_count = np.zeros(n, np.int64)
    for r0 in range(0, n, _BLOCK):
        r1 = min(n, r0 + _BLOCK)
        near = ~negative_mask(positions[r0:r1], positions, radius)  # (B, N), each place near itself
        near_sum = np.stack([slices[row].sum(0) for row in near])
        near_sq = near.astype(np.float64) @ sq
        neg_count[r0:r1] = n - near.sum(1)
        ps_mean[r0:r1] = estimate_ps(
            slices[r0:r1],
            presence[r0:r1],
            total.s1[None] - near_sum,
            total.r1[None] - near_sq,
            neg_count[r0:r1],
            res.sample(k, d),
            res.sample_mask(positions[r0:r1], radius),
            res.sample_sq(k),
        )
    total.negative_pairs = int(neg_count.sum())
    return SampledState(sampled_state(ps_mean, neg_count), total, np.full(n, n, np.int64))


class FreshEstimates:
    """PS values of the places of a sampled map, estimated when asked against the map as it is now.

    A stored estimate dates from the map size it was made at (at least the refresh bound), and a
    reader that cut clusters by it would cut by a stale value: grown place by place, the stored
    estimates of a 10k-place map kept the exact engine's ES+PS cluster sets for 0.73 of its places.
    Estimated when asked, as `batch_sampled` estimates a whole map (today's reservoir and running
    sums, less the places within 2P), a place's values no longer depend on when it came.
    O(size K D) a place, plus one read of its own slices and its near places'.
    """

    def __init__(
        self,
        read_slices: Callable[[np.ndarray], np.ndarray],
        positions: np.ndarray,
        presence: np.ndarray,
        moments: Moments,
        reservoir: Reservoir,
        radius: float,
    ) -> None:
        self._read = read_slices  # ascending rows -> (len, K, D) float64 distance slices
        self._positions = np.asarray(positions, np.float64).reshape(-1, 2)
        self._presence = np.asarray(presence, bool)
        self._near = NearIndex(radius, self._positions)
        self.moments = moments
        self.reservoir = reservoir
        self.radius = float(radius)

    def ps(self, rows: np.ndarray) -> np.ndarray:
        """(B, K) PS values of the places at `rows` as `ps_values` gives them: 0 for absent clusters, nan
        for every cluster of a place without negatives."""
        rows = np.asarray(rows, np.int64).reshape(-1)
        out = np.zeros((len(rows), self._presence.shape[1]))
        for b0 in range(0, len(rows), _BLOCK):
            out[b0 : b0 + _BLOCK] = self._block(rows[b0 : b0 + _BLOCK])
        return out

    def _block(self, rows: np.ndarray) -> np.ndarray:
        near = [self._near.near(self._positions[r]) for r in rows]  # each holds its own row
        m = len(self._positions) - np.array([len(rs) for rs in near])
        # a place with no negative (no position: every place is near it) is nan whatever its sums
        near = [rs if count else rows[j : j + 1] for j, (rs, count) in enumerate(zip(near, m, strict=True))]
        need = np.unique(np.concatenate([rows, *near]))
        slices = self._read(need)
        sq = (slices**2).sum(-1)
        picks = [np.searchsorted(need, rs) for rs in near]
        k, d = slices.shape[1:]
        mo = self.moments
        ps = estimate_ps(
            slices[np.searchsorted(need, rows)],
            self._presence[rows],
            mo.s1[None] - np.stack([slices[j].sum(0) for j in picks]),
            mo.r1[None] - np.stack([sq[j].sum(0) for j in picks]),
            m,
            self.reservoir.sample(k, d),
            self.reservoir.sample_mask(self._positions[rows], self.radius),
            self.reservoir.sample_sq(k),
        )
        return np.where(m[:, None] > 0, ps, np.nan)


def sampled_state(ps_mean: np.ndarray, neg_count: np.ndarray) -> UtilityState:
    """The stored form of PS estimates: ps_sum = m * PS (0 without negatives); es_sum = sum of ps_sum,
    the exact engine's form of the ES sums."""
    ps_mean = np.nan_to_num(np.asarray(ps_mean, np.float64), nan=0.0)
    neg_count = np.asarray(neg_count, np.int64)
    ps_sum = ps_mean * neg_count[:, None]
    return UtilityState(ps_sum, neg_count, ps_sum.sum(0))


class RefreshQueue:
    """Rows in refresh order, (estimated_at, row) ascending: the stalest in front. Keys only grow, so
    a row that takes the map's size goes to the back; O(1) amortised per row moved."""

    def __init__(self, estimated_at: np.ndarray) -> None:
        at = np.asarray(estimated_at, np.int64)
        order = np.lexsort((np.arange(len(at)), at))
        self._rows = np.zeros(max(16, 2 * len(at)), np.int64)
        self._rows[: len(at)] = order
        self._head, self._tail = 0, len(at)

    def front(self, count: int) -> np.ndarray:
        return self._rows[self._head : min(self._tail, self._head + count)]

    def pop(self, count: int) -> np.ndarray:
        rows = self.front(count).copy()
        self._head += len(rows)
        return rows

    def push(self, rows: np.ndarray) -> None:
        """Rows that just took the map's size (the largest key), in row order."""
        rows = np.sort(np.asarray(rows, np.int64))
        if self._tail + len(rows) > self._rows.shape[0]:
            live = self._rows[self._head : self._tail]
            grown = np.zeros(max(16, 2 * (len(live) + len(rows))), np.int64)
            grown[: len(live)] = live
            self._rows, self._head, self._tail = grown, 0, len(live)
        self._rows[self._tail : self._tail + len(rows)] = rows
        self._tail += len(rows)


def staleness_bound(n: int, refresh: int) -> int:
    """The smallest map size a place's estimate may date from on a map of n places (module doc)."""
    return -(-(refresh * n + 1) // (refresh + 1)) if refresh else 1


class SampledUtility:
    """The in-memory state of a map under the estimator: positions, ranks and estimate sizes of every
    place, the refresh queue, the reservoir, the running sums. O(N) small numbers (about 80 bytes a
    place with the buffers' spare room and the neighbour grid) plus size x K x D floats."""

    def __init__(
        self,
        num_clusters: int,
        radius: float,
        positions: np.ndarray,
        moments: Moments,
        reservoir: Reservoir,
        estimated_at: np.ndarray | None = None,
        refresh: int = 0,
    ) -> None:
        self.num_clusters = int(num_clusters)
        self.radius = float(radius)
        self.refresh = int(refresh)
        self._near = NearIndex(self.radius, positions)
        self._n = len(self._near.positions)
        self._at = np.zeros(max(16, 2 * self._n), np.int64)
        self._at[: self._n] = self._n if estimated_at is None else np.asarray(estimated_at, np.int64)
        self.queue = RefreshQueue(self._at[: self._n])
        self.moments = moments
        self.reservoir = reservoir

    @property
    def n(self) -> int:
        return self._n

    @property
    def positions(self) -> np.ndarray:
        return self._near.positions

    @property
    def estimated_at(self) -> np.ndarray:
        """(N,) the map size each place's stored estimate was made at."""
        return self._at[: self.n]

    def near(self, position: np.ndarray) -> np.ndarray:
        """Rows of the places within 2P of a position (not its negatives)."""
        return self._near.near(position)

    def append_foreign(self, position: np.ndarray) -> np.ndarray:
        """A place another writer stored (its sums are already in the map's moments); the rows it
        refreshed, as `add` would have."""
        return self._append(position)

    def _append(self, position: np.ndarray) -> np.ndarray:
        if self.n == self._at.shape[0]:
            self._at = np.concatenate([self._at, np.zeros_like(self._at)])
        self._near.add(position)
        self._n += 1
        return self._schedule()

    def _schedule(self) -> np.ndarray:
        """After the place at row n - 1 came: the up to R stalest rows with an estimate older than the
        map's size n; they and the new row take n (the caller re-estimates them now)."""
        n = self.n
        front = self.queue.front(self.refresh)
        due = self.queue.pop(int((self._at[front] < n).sum())) if self.refresh else front[:0]
        self._at[due] = n
        self._at[n - 1] = n
        self.queue.push(np.append(due, n - 1))
        return due

    def add(
        self,
        rank: int,
        slices: np.ndarray,
        presence: np.ndarray,
        position: np.ndarray,
        near_slices: np.ndarray,
    ) -> tuple[np.ndarray, int, np.ndarray]:
        """Estimate a new place's PS values against the map, then add it: (PS values (K,), negatives,
        the rows now due for `estimate`). near_slices: (T, K, D) slices of the places `near(position)`
        named, in that order."""
        x = np.asarray(slices, np.float64)
        pos = np.asarray(position, np.float64).reshape(2)
        k, d = x.shape
        ps, m = self._estimate(x, presence, pos, near_slices)
        mo = self.moments
        mo.s1 = mo.s1 + x
        mo.r1 = mo.r1 + (x**2).sum(-1)
        mo.n += 1
        mo.negative_pairs += 2 * m
        self.reservoir.offer(int(rank), pos, x)
        return ps, m, self._append(pos)

    def estimate(
        self, row: int, slices: np.ndarray, presence: np.ndarray, near_slices: np.ndarray
    ) -> tuple[np.ndarray, int]:
        """Re-estimate the place at `row` against the map as it is now: (PS values (K,), negatives).
        near_slices: the slices of the places `near(positions[row])` names (the place among them)."""
        return self._estimate(np.asarray(slices, np.float64), presence, self.positions[row], near_slices)

    def _estimate(
        self, x: np.ndarray, presence: np.ndarray, pos: np.ndarray, near_slices: np.ndarray
    ) -> tuple[np.ndarray, int]:
        k, d = x.shape
        near_slices = np.asarray(near_slices, np.float64).reshape(-1, k, d)
        mo = self.moments
        m = self.n - len(near_slices)
        ps = estimate_ps(
            x[None],
            np.asarray(presence, bool)[None],
            (mo.s1 - near_slices.sum(0))[None],
            (mo.r1 - (near_slices**2).sum((0, 2)))[None],
            np.array([m]),
            self.reservoir.sample(k, d),
            self.reservoir.sample_mask(np.asarray(pos).reshape(1, 2), self.radius),
            self.reservoir.sample_sq(k),
        )[0]
        return ps, m


def replay_sampled(
    ranks: np.ndarray,
    slices: np.ndarray,
    presence: np.ndarray,
    positions: np.ndarray,
    radius: float,
    size: int,
    switched_at: int,
    refresh: int,
    refresh_from: int | None = None,
) -> SampledState:
    """What a map under the estimator must hold, rebuilt from its places in id (commit) order: the first
    `switched_at` estimated together when the map moved to the estimator, each later one against the
    places before it, with `refresh` re-estimates after each. A stored map that differs from this was
    not written by the estimator.

    `refresh_from`: a map that was under the estimator before refresh existed kept its estimates at that
    size. Up to it no place was refreshed and the ES sum was the sum of PS values, which the upgrade
    scaled by the map's negative pairs per place.
    """
    slices = np.asarray(slices, np.float64)
    positions = np.asarray(positions, np.float64)
    n, k, d = slices.shape
    head = min(int(switched_at), n)
    first = batch_sampled(
        np.arange(head), ranks[:head], slices[:head], presence[:head], positions[:head], radius, size
    )
    ps_mean = np.zeros((n, k))
    neg_count = np.zeros(n, np.int64)
    ps_mean[:head] = np.nan_to_num(first.state.ps_sum / np.maximum(first.state.neg_count, 1)[:, None])
    neg_count[:head] = first.state.neg_count
    es_sum = first.state.es_sum
    moments = first.moments if head else Moments.empty(k, d)
    res = reservoir_of(np.arange(head), ranks[:head], positions[:head], slices[:head], size)
    engine = SampledUtility(k, radius, positions[:head], moments, res, first.estimated_at)
    kept_until = head if refresh_from is None else max(head, min(int(refresh_from), n))
    for i in range(head, n + 1):
        if i == kept_until and refresh_from is not None:  # the upgrade scaled the PS values' sum
            es_sum = ps_mean[:i].sum(0) * (engine.moments.negative_pairs / i if i else 0.0)
        if i == n:
            break
        engine.refresh = 0 if i < kept_until else int(refresh)
        near = engine.near(positions[i])
        ps, m, due = engine.add(int(ranks[i]), slices[i], presence[i], positions[i], slices[near])
        ps_mean[i], neg_count[i] = np.nan_to_num(ps, nan=0.0), m
        es_sum = es_sum + 2 * m * ps_mean[i]
        for row in due:
            fresh, m = engine.estimate(row, slices[row], presence[row], slices[engine.near(positions[row])])
            ps_mean[row], neg_count[row] = np.nan_to_num(fresh, nan=0.0), m
    state = sampled_state(ps_mean, neg_count)
    es = UtilityState(state.ps_sum, state.neg_count, es_sum)
    return SampledState(es, engine.moments, engine.estimated_at.copy())
