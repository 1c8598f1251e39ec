"""A causal place filter: localize the trajectory, not single frames (pure numpy, no I/O).

The places of one traverse, ordered by their sequence index, form a chain. The state is a belief over
(speed, place) pairs: speeds -k..k places per frame along the chain (k = max_speed), places 0..N-1.
Every frame the filter predicts (motion model) and then corrects (observation).

Motion model: a constant-speed walk along the chain. Each frame the speed steps to a neighbouring one
with probability `speed_change` (half each way; the extreme speeds reflect), the belief moves by its
speed (a move past a chain end leaves the map: clamping it there made the ends attract the belief), and
with probability `slip` it lands one place short of or past that (half each way): real streams run at
non-integer speed ratios against the map. On top, `jump_probability` of the mass is spread uniformly
over all states, the only way mass crosses traverses: a kidnapping, a wrong start, a gap in the stream.
Each step is a few shifts of the (2k + 1) x N state's rows: O(N * k).

Observation: most of a frame's C candidates are wrong places, so the shortlist's median score is the
chance level of this frame's matching (it varies with the query's texture and keypoint count, and with
the estimator and matcher). A shortlisted place's likelihood is its score over that level, floored at
one and raised to `score_power`; a place outside the shortlist gets `unlisted_likelihood` (1: being
missed by retrieval says no more than a below-median match). The map is scale-free, so one setting
serves RANSAC and USAC inlier counts and any matcher's score; a frame whose scores are all alike says
nothing.

The defaults were picked on GardensPoint day_right -> night_right, with day_left -> night_right
held out; docs/sequence-tuning.md has the figures. The ones not tuned, and why:
- max_speed = 3: a query may run at up to three times the map's frame rate (a dropped frame in two is
  2), and the belief must still follow a stream that stops (0) or reverses (-1). A track that keeps
  running at the fastest speed widens the speeds once (3 -> 6): a stream just faster than the model
  otherwise lags behind its own track while trusting it.
- jump_probability = 0.05: caps how far a wrong belief can bury any state; a kidnapped stream's old
  track loses against the new place by the new place's score ratio on each informative frame, so
  recovery takes log((1 - j) N (2k + 1) / j) / log(ratio) such frames (tests/test_sequence.py bounds it).
- trust_mass = 0.3: the belief within +-k of its peak; uniform belief gives (2k + 1) / N (0.035 at
  N = 200), a settled track gives most of 1 - j. Below 0.3 the belief is split between hypotheses and
  the single-frame answer is the safer one.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .config import SequenceSettings
from .errors import VprdbError

# The belief's precision. A million places hold 7 million states; in float32 a frame's prior and update
# took 66 ms against 129 in float64 (AMD EPYC 2-core machine), and GardensPoint's streams (forward,
# reversed, every 2nd frame, at 640x480 and 160x120) and Nordland's got the same answers from either
# (docs/map-size.md).
STATE = np.float32


@dataclass(frozen=True)
class FilterStep:
    """The filter's answer after one frame; places are indices into the map's 0..N-1."""

    place: int  # argmax of the posterior over places (summed over speeds)
    mass: float  # posterior mass within +-max_speed places of `place` on its chain
    speed: int  # the most probable speed at `place`, in places per frame along its chain
    frame_place: int  # the single-frame answer: the frame's own, else the top-scoring candidate
    trusted: str  # "sequence" when mass >= trust_mass, else "frame"
    answer: int  # place if trusted == "sequence" else frame_place
    jumped: bool  # place moved > 2 * fastest speed along its chain, or changed chain, since the last step


@dataclass(frozen=True)
class Chains:
    """Places sorted by (traverse, sequence index): the order the filter works in."""

    order: np.ndarray  # sorted position -> place index
    position: np.ndarray  # place index -> sorted position
    chain: np.ndarray  # sorted position -> chain number
    before: np.ndarray  # sorted position -> places before it on its chain
    after: np.ndarray  # sorted position -> places after it on its chain


def build_chains(traverse_ids: np.ndarray, seq_index: np.ndarray) -> Chains:
    """Sort places into chains; places need not be contiguous or ordered in the input arrays."""
    traverse_ids, seq_index = np.asarray(traverse_ids), np.asarray(seq_index)
    if traverse_ids.ndim != 1 or traverse_ids.shape != seq_index.shape or traverse_ids.size == 0:
        raise VprdbError(
            f"traverse_ids and seq_index must be equal-length non-empty 1-D arrays "
            f"(got shapes {traverse_ids.shape} and {seq_index.shape})"
        )
    n = traverse_ids.size
    order = np.lexsort((seq_index, traverse_ids))
    position = np.empty(n, np.int64)
    position[order] = np.arange(n)
    sorted_ids = traverse_ids[order]
    new_chain = np.r_[True, sorted_ids[1:] != sorted_ids[:-1]]
    chain = np.cumsum(new_chain) - 1
    starts = np.flatnonzero(new_chain)
    ends = np.r_[starts[1:], n]  # exclusive
    before = np.arange(n) - starts[chain]
    after = ends[chain] - 1 - np.arange(n)
    return Chains(order, position, chain, before, after)


@dataclass(frozen=True)
class Moves:
    """Where the motion model's states may go, in sorted order (speeds -k..k as rows 0..2k)."""

    inside: np.ndarray  # (2k + 1, N) bool: the state's own speed keeps it on its chain
    cut: np.ndarray  # sorted positions i whose next position, i + 1, starts another chain
    first: np.ndarray  # the sorted positions that start a chain (a slip back stays there)
    last: np.ndarray  # the sorted positions that end a chain (a slip ahead stays there)


def build_moves(chains: Chains, max_speed: int) -> Moves:
    """The motion model's chain ends for every (speed, place) state.

    A move past a chain end leaves the map (the state's mass is dropped): clamping it to the end
    instead piled every fast hypothesis near an end onto the end place, which then won at the start of
    a stream. A slip past an end stays at the end.
    """
    speeds = np.arange(-max_speed, max_speed + 1)[:, None]
    inside = (speeds >= -chains.before) & (speeds <= chains.after)
    cut = np.flatnonzero(chains.chain[1:] != chains.chain[:-1])
    return Moves(inside, cut, np.flatnonzero(chains.before == 0), np.flatnonzero(chains.after == 0))


# Columns of the state the prior is made in at a time. At a million places every whole-array pass of the
# prior went to memory (a 28 MB state and its working arrays); a block's rows and working arrays stay in
# the CPU's cache (docs/map-size.md).
BLOCK = 65536
# Threads the blocks are shared between, each with working arrays of its own (numpy releases the GIL
# while it computes): 18 -> 11 ms a frame at 1M places on 2 cores.
LANES = min(2, os.cpu_count() or 1)
Work = tuple[np.ndarray, np.ndarray, np.ndarray]
_helpers: ThreadPoolExecutor | None = None


def prior_work(shape: tuple[int, int], dtype: type = STATE, block: int = BLOCK, lanes: int = 1) -> list[Work]:
    """The working arrays `predict` needs for a belief of `shape`, three a lane (the filter keeps them:
    fresh arrays a frame cost page faults)."""
    rows, n = shape
    width = min(block, n) + 2 * ((rows - 1) // 2 + 1)
    return [tuple(np.empty((rows, width), dtype) for _ in range(3)) for _ in range(lanes)]


def predict(
    belief: np.ndarray,
    moves: Moves,
    settings: SequenceSettings,
    out: np.ndarray | None = None,
    work: list[Work] | None = None,
    block: int = BLOCK,
    marginal: np.ndarray | None = None,
) -> np.ndarray:
    """Motion prior over (speed, place) in sorted order: speed change, move, slip, uniform jump.

    Made `block` columns at a time into `out` (a new array when not given), with `work` from
    `prior_work`: a block's prior needs the belief up to k + 1 places beyond it, so each block is
    computed over that wider window and only its own columns kept. With several lanes of `work`, lane
    i makes blocks i, i + lanes, ... in a thread of its own. Every element goes through the same
    operations in the same order whatever the blocks and lanes, so the prior depends on neither.
    `marginal` (N,), when given, receives the prior summed over speeds, block by block.
    """
    rows, n = belief.shape
    out = np.empty_like(belief) if out is None else out
    work = prior_work(belief.shape, belief.dtype, block) if work is None else work
    halo = (rows - 1) // 2 + 1
    j = settings.jump_probability

    def make(lane: int, a: int, b: int) -> None:
        lo, hi = max(a - halo, 0), min(b + halo, n)
        mixed, moved, made = (w[:, : hi - lo] for w in work[lane])
        _move(belief[:, lo:hi], _window(moves, lo, hi), settings, mixed, moved, made)
        np.multiply(made[:, a - lo : b - lo], 1.0 - j, out=out[:, a:b])
        out[:, a:b] += j / belief.size
        if marginal is not None:
            np.sum(out[:, a:b], axis=0, out=marginal[a:b])

    in_blocks(n, make, len(work), block)
    return out


def in_blocks(n: int, task: Callable[[int, int, int], None], lanes: int, block: int = BLOCK) -> None:
    """task(lane, a, b) for the column blocks [a, b) of 0..n; lane i takes blocks i, i + lanes, ..., lane
    0 in this thread and the others in helper threads. The tasks must not depend on one another."""
    starts = range(0, n, block)
    lanes = max(1, min(lanes, len(starts)))

    def run(lane: int) -> None:
        for a in starts[lane::lanes]:
            task(lane, a, min(a + block, n))

    others = [_helper_threads().submit(run, lane) for lane in range(1, lanes)]
    run(0)
    for other in others:
        other.result()


def _helper_threads() -> ThreadPoolExecutor:
    global _helpers
    if _helpers is None:
        _helpers = ThreadPoolExecutor(max(1, LANES - 1), thread_name_prefix="vprdb-filter")
    return _helpers


def _window(moves: Moves, lo: int, hi: int) -> Moves:
    """The chain ends among columns lo..hi - 1, in the window's own coordinates."""

    def within(positions: np.ndarray, end: int) -> np.ndarray:
        return positions[np.searchsorted(positions, lo) : np.searchsorted(positions, end)] - lo

    cut, first, last = within(moves.cut, hi - 1), within(moves.first, hi), within(moves.last, hi)
    return Moves(moves.inside[:, lo:hi], cut, first, last)


def _move(
    belief: np.ndarray,
    moves: Moves,
    settings: SequenceSettings,
    mixed: np.ndarray,
    moved: np.ndarray,
    out: np.ndarray,
) -> None:
    """Speed change, move and slip of a window of columns into `out`; `mixed` and `moved` are written
    over. Every state of a row moves by the row's speed, so a move is a shift of the row and a slip a
    shift by one (each target has at most two sources, so the sums do not depend on the order). The
    columns within k + 1 of a window edge that is no chain end lack their sources beyond it."""
    c = settings.speed_change
    share = 0.5 * c
    np.multiply(belief, 1.0 - c, out=mixed)
    np.multiply(belief[:-1], share, out=moved[:-1])
    mixed[1:] += moved[:-1]
    np.multiply(belief[1:], share, out=moved[1:])
    mixed[:-1] += moved[1:]
    mixed[0] += share * belief[0]  # the extreme speeds reflect
    mixed[-1] += share * belief[-1]
    mixed *= moves.inside  # a move past its chain's end leaves the map
    k, n = (belief.shape[0] - 1) // 2, belief.shape[1]
    for row, speed in enumerate(range(-k, k + 1)):
        if speed > 0:
            moved[row, :speed] = 0.0
            moved[row, speed:] = mixed[row, : n - speed]
        elif speed < 0:
            moved[row, speed:] = 0.0
            moved[row, :speed] = mixed[row, -speed:]
        else:
            moved[row] = mixed[row]
    slip = settings.slip
    np.multiply(moved, 1.0 - slip, out=out)
    if slip:
        slipped = mixed  # free again
        slipped[:, :-1] = moved[:, 1:]  # back: from the next place of the chain
        slipped[:, -1] = 0.0
        slipped[:, moves.cut] = 0.0
        slipped[:, moves.first] += moved[:, moves.first]
        slipped *= 0.5 * slip
        out += slipped
        slipped[:, 1:] = moved[:, :-1]  # ahead: from the place before
        slipped[:, 0] = 0.0
        slipped[:, moves.cut + 1] = 0.0
        slipped[:, moves.last] += moved[:, moves.last]
        slipped *= 0.5 * slip
        out += slipped


def likelihood(
    n: int, positions: np.ndarray, scores: np.ndarray, power: float, unlisted: float
) -> np.ndarray:
    """Relative observation likelihood of every place (sorted order): score over the shortlist median,
    scaled so that the most likely place has 1 (made from logarithms: no power overflows).

    Every unlisted place has the same value, so only the shortlist's and that one are exponentiated
    (at a million places exponentiating each place's took 11 ms a frame).
    """
    positive = scores[scores > 0]
    if positive.size == 0:  # nothing matched anywhere: the frame says nothing about the shortlist
        listed = np.zeros(positions.size)
    else:
        chance = max(float(np.median(scores)), float(positive.min()))
        listed = power * np.log(np.maximum(scores / chance, 1.0))
    logs = np.r_[np.log(unlisted), listed]
    top = logs.max() if positions.size < n else listed.max()
    values = np.exp(logs - top).astype(STATE)
    like = np.full(n, values[0], STATE)
    like[positions] = values[1:]
    return like


def _is_count(value: object, low: int) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool) and value >= low


MAX_SPEED = 1000  # places per frame; the filter holds (2 max_speed + 1) x places beliefs
# A track at the fastest speed for this many frames running doubles the speeds, once (`PlaceFilter._widen`):
# 3 -> 6 by default. Widening again (to 12) lost 2.5 points on day_right's every 5th night frame (87.5
# against 90.0, docs/sequence-tuning.md).
WIDEN_AFTER = 3
WIDEN_LIMIT = 2


def check_settings(settings: SequenceSettings) -> None:
    """Refuse settings that make the filter meaningless, naming the setting."""
    problems = {
        "max_speed": not (
            isinstance(settings.max_speed, int | np.integer) and 0 <= settings.max_speed <= MAX_SPEED
        ),
        "speed_change": not 0.0 <= settings.speed_change <= 1.0,
        "slip": not 0.0 <= settings.slip <= 1.0,
        "jump_probability": not 0.0 <= settings.jump_probability <= 1.0,
        "score_power": not settings.score_power > 0.0,
        "unlisted_likelihood": not settings.unlisted_likelihood > 0.0,
        "trust_mass": not 0.0 <= settings.trust_mass <= 1.0,
        "verify_reach": settings.verify_reach is not None and not _is_count(settings.verify_reach, 0),
        "verify_first": not _is_count(settings.verify_first, 1),
    }
    bad = [name for name, wrong in problems.items() if wrong]
    if bad:
        name = bad[0]
        raise VprdbError(
            f"sequence setting {name}={getattr(settings, name)!r} is out of range "
            f"(max_speed an integer in 0..{MAX_SPEED}; speed_change, slip, jump_probability and trust_mass "
            "in [0, 1]; "
            "score_power and unlisted_likelihood > 0; verify_reach an integer >= 0 or None, verify_first "
            "an integer >= 1)"
        )


class PlaceFilter:
    """Forward (Bayes) filter over a map's places and the stream's speed, fed one shortlist a frame."""

    def __init__(
        self,
        traverse_ids: np.ndarray,
        seq_index: np.ndarray,
        settings: SequenceSettings = SequenceSettings(),
    ) -> None:
        check_settings(settings)
        self.settings = settings
        self.chains = build_chains(traverse_ids, seq_index)
        self.num_places = self.chains.order.size
        self._prior_marginal = np.empty(self.num_places, STATE)  # the prior summed over speeds
        self._marginal = np.empty(self.num_places, STATE)  # the posterior's
        self.speeds = -1  # the motion model's fastest speed, max_speed until a stream outruns it
        self.reset()

    def _allocate(self, speeds: int) -> None:
        """The state arrays for speeds -speeds..speeds; the belief's values are left to the caller."""
        if speeds != self.speeds:
            self.speeds = speeds
            self._moves = build_moves(self.chains, speeds)
            shape = (2 * speeds + 1, self.num_places)
            self._belief = np.empty(shape, STATE)
            # the prior is made in `_spare`, which then becomes the posterior: no state array is
            # allocated a frame (see `predict`)
            self._spare = np.empty(shape, STATE)
            self._work = prior_work(shape, lanes=LANES)

    def reset(self) -> None:
        """Forget the stream: a uniform belief over max_speed's speeds, and no previous answer to have
        jumped from."""
        self._allocate(self.settings.max_speed)
        self._belief[:] = 1.0 / self._belief.size
        self._prior: np.ndarray | None = None  # this frame's motion prior, once asked for
        self._last: int | None = None
        self._at_fastest = 0  # frames in a row whose track ran at the fastest speed

    def _widen(self, step: FilterStep) -> None:
        """Double the speeds once a track (half the trusted mass or more) has run at the fastest of them
        for `WIDEN_AFTER` frames running, up to `WIDEN_LIMIT` x max_speed. A stream faster than the model
        follows its track at the fastest speed plus slips and falls further behind it each frame while
        still trusting it (GardensPoint's night frames, every 4th against max_speed 3: 62% right against
        92% single frame). Each new speed starts with the belief of the fastest one on its side: from
        where the track is, the next frame's evidence chooses among them."""
        k = self.speeds
        limit = WIDEN_LIMIT * self.settings.max_speed
        forming = step.mass >= 0.5 * self.settings.trust_mass  # a track, trusted or about to be
        fastest = forming and k > 0 and abs(step.speed) == k
        self._at_fastest = self._at_fastest + 1 if fastest else 0
        if self._at_fastest < WIDEN_AFTER or k >= limit:
            return
        wide = min(2 * k, limit)
        old = self._belief
        self._allocate(wide)
        belief = self._belief
        belief[wide - k : wide + k + 1] = old
        belief[: wide - k] = old[0]
        belief[wide + k + 1 :] = old[-1]
        belief /= belief.sum(dtype=np.float64)
        self._at_fastest = 0

    @property
    def belief(self) -> np.ndarray:
        """(N,) float64 posterior over places (summed over speeds), in the map's place order."""
        return self._belief.sum(axis=0, dtype=np.float64)[self.chains.position]

    def within_reach(self, a: int, b: int) -> bool:
        """Whether places a and b (map indices) lie on one chain within max_speed places of each other."""
        pa, pb = int(self.chains.position[a]), int(self.chains.position[b])
        same_chain = self.chains.chain[pa] == self.chains.chain[pb]
        return bool(same_chain and abs(pa - pb) <= self.settings.max_speed)

    def prior(self) -> np.ndarray:
        """(2k + 1, N) the motion prior of the coming frame, in sorted order (computed once a frame)."""
        if self._prior is None:
            self._prior = predict(
                self._belief,
                self._moves,
                self.settings,
                self._spare,
                self._work,
                marginal=self._prior_marginal,
            )
        return self._prior

    def plausible(self, candidate_places: np.ndarray) -> np.ndarray:
        """(C,) bool: the candidates of the coming frame worth verifying, in their retrieval order.

        Once the prior settles on a track (its mass within +-max_speed of its peak reaches trust_mass),
        only candidates within `verify_reach` places of the peak on its chain, and the first
        `verify_first` by retrieval (the way out of a wrong track), are; otherwise all are.
        """
        places = np.asarray(candidate_places, np.int64)
        s, chains = self.settings, self.chains
        if s.verify_reach is None:
            return np.ones(places.size, bool)
        self.prior()
        marginal = self._prior_marginal
        peak = int(np.argmax(marginal))
        lo = peak - min(s.max_speed, int(chains.before[peak]))
        hi = peak + min(s.max_speed, int(chains.after[peak]))
        if marginal[lo : hi + 1].sum() < s.trust_mass:
            return np.ones(places.size, bool)
        positions = chains.position[places]
        keep = (chains.chain[positions] == chains.chain[peak]) & (np.abs(positions - peak) <= s.verify_reach)
        keep[: s.verify_first] = True
        return keep

    def update(
        self, candidate_places: np.ndarray, scores: np.ndarray, frame_answer: int | None = None
    ) -> FilterStep:
        """Predict with the motion model, correct with this frame's shortlist, and answer.

        `frame_answer` is the frame's own answer among the candidates, what an untrusted track answers
        (default: the top-scoring candidate). The query ranks its candidates by a fused score, not by
        the scores the filter weighs, so it passes its own top-1.
        """
        places, scores = check_shortlist(candidate_places, scores, self.num_places)
        frame_place = check_frame_answer(frame_answer, places, scores)
        s = self.settings
        positions = self.chains.position[places]
        posterior, self._prior = self.prior(), None
        like = likelihood(self.num_places, positions, scores, s.score_power, s.unlisted_likelihood)
        n = self.num_places

        def weigh(lane: int, a: int, b: int) -> None:
            posterior[:, a:b] *= like[a:b]

        def normalize(lane: int, a: int, b: int) -> None:
            posterior[:, a:b] /= total
            np.sum(posterior[:, a:b], axis=0, out=self._marginal[a:b])

        in_blocks(n, weigh, LANES)
        total = posterior.sum()
        if not total > 0.0:  # the belief underflowed: restart from this frame's evidence alone
            posterior[:] = like
            total = posterior.sum()
        in_blocks(n, normalize, LANES)
        self._belief, self._spare = posterior, self._belief
        step = self._answer(frame_place)
        self._widen(step)
        return step

    def _answer(self, frame_place: int) -> FilterStep:
        k, chains = self.settings.max_speed, self.chains
        marginal = self._marginal
        i = int(np.argmax(marginal))
        lo, hi = i - min(k, int(chains.before[i])), i + min(k, int(chains.after[i]))
        mass = float(marginal[lo : hi + 1].sum())
        speed = int(np.argmax(self._belief[:, i])) - self.speeds
        last, self._last = self._last, i
        jumped = last is not None and (
            chains.chain[i] != chains.chain[last] or abs(i - last) > 2 * self.speeds
        )
        place = int(chains.order[i])
        trusted = "sequence" if mass >= self.settings.trust_mass else "frame"
        answer = place if trusted == "sequence" else frame_place
        return FilterStep(place, mass, speed, frame_place, trusted, answer, bool(jumped))


def check_shortlist(
    candidate_places: np.ndarray, scores: np.ndarray, num_places: int
) -> tuple[np.ndarray, np.ndarray]:
    """A frame's shortlist as (distinct place indices in 0..num_places-1, finite scores >= 0)."""
    places = np.asarray(candidate_places)
    scores = np.asarray(scores, dtype=np.float64)
    if places.ndim != 1 or places.shape != scores.shape or places.size == 0:
        raise VprdbError(
            f"candidate_places and scores must be equal-length non-empty 1-D arrays "
            f"(got shapes {places.shape} and {scores.shape})"
        )
    if not np.issubdtype(places.dtype, np.integer):
        raise VprdbError(f"candidate_places must be integer place indices (got dtype {places.dtype})")
    if places.min() < 0 or places.max() >= num_places:
        raise VprdbError(f"candidate_places must lie in 0..{num_places - 1}")
    if np.unique(places).size != places.size:
        raise VprdbError("candidate_places must be distinct")
    if not (np.isfinite(scores).all() and (scores >= 0).all()):
        raise VprdbError("scores must be finite and >= 0")
    return places, scores


def check_frame_answer(frame_answer: int | None, places: np.ndarray, scores: np.ndarray) -> int:
    """The frame's own answer: `frame_answer`, which must be one of the candidates, or the top-scoring
    candidate."""
    if frame_answer is None:
        return int(places[np.argmax(scores)])
    if not _is_count(frame_answer, 0) or int(frame_answer) not in places:
        raise VprdbError(f"frame_answer must be one of candidate_places (got {frame_answer!r})")
    return int(frame_answer)


class AlignedFilter:
    """The place filter over a map of aligned traverses: place i of every traverse stands at one spot.

    A frames map says so itself (every traverse's frame i has position i). Filtering each traverse as
    its own chain split the belief, and each frame's evidence, between copies of one route; here the
    spots form one chain and a spot's likelihood is its best-scoring place in the shortlist, so another
    traverse adds evidence instead. Same interface and `FilterStep` as `PlaceFilter`, in place indices:
    a spot answers with its place that scored best this frame (its first place if none was listed).
    """

    def __init__(self, seq_index: np.ndarray, settings: SequenceSettings = SequenceSettings()) -> None:
        seq_index = np.asarray(seq_index)
        self.spots, self._first, self.spot_of = np.unique(seq_index, return_index=True, return_inverse=True)
        self.filter = PlaceFilter(np.zeros(len(self.spots), np.int64), self.spots, settings)
        self.num_places = seq_index.size

    def reset(self) -> None:
        self.filter.reset()

    @property
    def belief(self) -> np.ndarray:
        """(N,) each place's spot belief (the twins of a spot share it)."""
        return self.filter.belief[self.spot_of]

    def within_reach(self, a: int, b: int) -> bool:
        """Whether places a and b (map indices) stand within max_speed spots of each other."""
        return self.filter.within_reach(int(self.spot_of[a]), int(self.spot_of[b]))

    def plausible(self, candidate_places: np.ndarray) -> np.ndarray:
        """(C,) bool: the candidates worth verifying, as `PlaceFilter.plausible` says of their spots."""
        return self.filter.plausible(self.spot_of[np.asarray(candidate_places, np.int64)])

    def update(
        self, candidate_places: np.ndarray, scores: np.ndarray, frame_answer: int | None = None
    ) -> FilterStep:
        places, scores = check_shortlist(candidate_places, scores, self.num_places)
        frame_place = check_frame_answer(frame_answer, places, scores)
        spots = self.spot_of[places]
        order = np.lexsort((-scores, spots))  # by spot, best score first within each
        first = order[np.r_[True, spots[order][1:] != spots[order][:-1]]]
        step = self.filter.update(spots[first], scores[first], frame_answer=int(self.spot_of[frame_place]))
        best = dict(zip(spots[first].tolist(), places[first].tolist(), strict=True))

        def place_at(spot: int) -> int:
            return best.get(spot, int(self._first[spot]))

        place = place_at(step.place)
        answer = place if step.trusted == "sequence" else frame_place
        return dataclasses.replace(step, place=place, frame_place=frame_place, answer=answer)


def build_filter(
    traverse_ids: np.ndarray, seq_index: np.ndarray, settings: SequenceSettings, aligned: bool
) -> PlaceFilter | AlignedFilter:
    """The filter of a map: one chain of spots when its traverses are aligned, else one per traverse."""
    return AlignedFilter(seq_index, settings) if aligned else PlaceFilter(traverse_ids, seq_index, settings)
