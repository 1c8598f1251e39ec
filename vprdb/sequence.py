"""A causal place filter: localize the trajectory, not single frames (pure numpy, no I/O).

The state is a belief over the map's N places. The places of one traverse, ordered by their sequence
index, form a chain; every frame the filter predicts (motion model) and then corrects (observation).

Motion model. From a place, the stream moves along its chain by d places, d in -k..k (k = max_speed),
every reachable offset equally likely: a uniform kernel. Given only a bound on the speed ratio between
query and map, and no knowledge of direction, the uniform kernel is the maximum-entropy choice; a
triangular one would favour stopping and penalise a stream that runs at twice the map's frame rate. A
place near a chain end spreads its mass over the offsets that stay on the chain (each place's outgoing
mass sums to one), so chain ends neither lose nor leak mass. On top, `jump_probability` of the mass is
spread uniformly over all N places, the only way mass crosses traverses: a kidnapping, a wrong start,
a gap in the stream. The prediction is a handful of shifted adds along the sorted place order,
O(N * k).

Observation. The shortlist's places get relative likelihood exp(score / score_temperature) (a
Boltzmann map: monotone, and a frame whose scores are all low says little, unlike a map normalised by
the frame's best score); places outside the shortlist get `likelihood_floor` times the shortlist's
smallest likelihood, since retrieval missed them but can be wrong.

Why these defaults (chosen from the method's definitions, before any evaluation):
- max_speed = 3: a query may run at up to three times the map's frame rate (a dropped frame in two is
  2), and the belief must still follow a stream that stops (0) or reverses (-1).
- jump_probability = 0.05: caps how far a wrong belief can bury any place at (1 - j) / (j / N); with
  the floor below, a kidnapped stream's old peak loses a factor 1 / floor per frame against the new
  place, so recovery takes about log(N / j) / log(1 / floor) frames (2-4 frames for N = 200 to 10k),
  while a lone wrong frame costs the true chain only the mass it gives to one candidate.
- likelihood_floor = 0.02: the chance that the true place is outside the top C, per place, relative to
  the weakest shortlisted place. With Recall@20 around 90%, a shortlist slot holds the truth with
  ~0.9/20 and an outside place with ~0.1/(N - 20): 0.01 at N = 200 and less for larger maps, so 0.02 is
  the conservative (less confident) end.
- score_temperature: score = inliers / (query keypoints + candidate kept keypoints). At ~2k keypoints a
  side, a wrong pair keeps ~10-20 chance RANSAC inliers (score ~0.004, spread ~0.002) and a right
  night-vs-day pair 40-150 (0.01-0.04). The temperature is the score step worth one e-fold of
  evidence. The a-priori choice was 0.01 (~40 inliers). On GardensPoint day_right -> night_right it
  made the filter worse than single frames (Recall@1 77.0 against 94.0): night scores of right and
  wrong candidates differ by only 0.002-0.02, so the observation barely counted and the symmetric
  motion kernel let the belief lag. Tuned on that pair alone (issue 9 allows one), 0.001 gave 96.5
  forward, 97.5 reversed, 94.0 with every 2nd frame dropped; day_left -> night_right is the held-out
  pair (README).
- trust_mass = 0.3: the belief within +-k of its peak; uniform belief gives (2k + 1) / N (0.035 at
  N = 200), a settled track gives most of 1 - j. Below 0.3 the belief is split between hypotheses and
  the single-frame answer is the safer one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import SequenceSettings
from .errors import VprdbError


@dataclass(frozen=True)
class FilterStep:
    """The filter's answer after one frame; places are indices into the map's 0..N-1."""

    place: int  # argmax of the posterior
    mass: float  # posterior mass within +-max_speed places of `place` on its chain
    frame_place: int  # the single-frame answer: the top-scoring candidate
    trusted: str  # "sequence" when mass >= trust_mass, else "frame"
    answer: int  # place if trusted == "sequence" else frame_place
    jumped: bool  # place moved > 2 * max_speed along its chain, or changed chain, since the last step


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


def predict(belief: np.ndarray, chains: Chains, max_speed: int, jump_probability: float) -> np.ndarray:
    """Motion prior in sorted order: uniform moves of -k..k along each chain, plus a uniform jump."""
    k = max_speed
    reach = 1 + np.minimum(chains.before, k) + np.minimum(chains.after, k)
    share = belief / reach
    prior = share.copy()
    for d in range(1, k + 1):
        # Target i receives from i - d (a forward move) and from i + d (a backward one) on its chain.
        np.add(prior[d:], share[:-d], out=prior[d:], where=chains.before[d:] >= d)
        np.add(prior[:-d], share[d:], out=prior[:-d], where=chains.after[:-d] >= d)
    return (1.0 - jump_probability) * prior + jump_probability / belief.size


def likelihood(
    n: int, positions: np.ndarray, scores: np.ndarray, temperature: float, floor: float
) -> np.ndarray:
    """Relative observation likelihood of every place (sorted order) given the shortlist's scores."""
    weights = np.exp((scores - scores.max()) / temperature)
    like = np.full(n, floor * weights.min())
    like[positions] = weights
    return like


def check_settings(settings: SequenceSettings) -> None:
    """Refuse settings that make the filter meaningless, naming the setting."""
    problems = {
        "max_speed": not (isinstance(settings.max_speed, int | np.integer) and settings.max_speed >= 0),
        "jump_probability": not 0.0 <= settings.jump_probability <= 1.0,
        "likelihood_floor": not 0.0 < settings.likelihood_floor <= 1.0,
        "score_temperature": not settings.score_temperature > 0.0,
        "trust_mass": not 0.0 <= settings.trust_mass <= 1.0,
    }
    bad = [name for name, wrong in problems.items() if wrong]
    if bad:
        name = bad[0]
        raise VprdbError(
            f"sequence setting {name}={getattr(settings, name)!r} is out of range "
            "(max_speed >= 0 integer, jump_probability and trust_mass in [0, 1], "
            "likelihood_floor in (0, 1], score_temperature > 0)"
        )


class PlaceFilter:
    """Forward (Bayes) filter over a map's places, fed with one frame's shortlist at a time."""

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
        self.reset()

    def reset(self) -> None:
        """Forget the stream: a uniform belief, and no previous answer to have jumped from."""
        self._belief = np.full(self.num_places, 1.0 / self.num_places)
        self._last: int | None = None

    @property
    def belief(self) -> np.ndarray:
        """(N,) float64 posterior over places, in the map's place order."""
        return self._belief[self.chains.position]

    def update(self, candidate_places: np.ndarray, scores: np.ndarray) -> FilterStep:
        """Predict with the motion model, correct with this frame's shortlist, and answer."""
        places, scores = self._check(candidate_places, scores)
        s, chains = self.settings, self.chains
        positions = chains.position[places]
        prior = predict(self._belief, chains, s.max_speed, s.jump_probability)
        posterior = prior * likelihood(
            self.num_places, positions, scores, s.score_temperature, s.likelihood_floor
        )
        total = posterior.sum()
        if not total > 0.0:  # the observation underflowed against the belief: restart from it alone
            posterior = likelihood(self.num_places, positions, scores, s.score_temperature, 1.0)
            total = posterior.sum()
        self._belief = posterior / total
        return self._answer(int(places[np.argmax(scores)]))

    def _answer(self, frame_place: int) -> FilterStep:
        k, chains = self.settings.max_speed, self.chains
        i = int(np.argmax(self._belief))
        lo, hi = i - min(k, int(chains.before[i])), i + min(k, int(chains.after[i]))
        mass = float(self._belief[lo : hi + 1].sum())
        last, self._last = self._last, i
        jumped = last is not None and (chains.chain[i] != chains.chain[last] or abs(i - last) > 2 * k)
        place = int(chains.order[i])
        trusted = "sequence" if mass >= self.settings.trust_mass else "frame"
        answer = place if trusted == "sequence" else frame_place
        return FilterStep(place, mass, frame_place, trusted, answer, bool(jumped))

    def _check(self, candidate_places: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        places = np.asarray(candidate_places)
        scores = np.asarray(scores, dtype=np.float64)
        if places.ndim != 1 or places.shape != scores.shape or places.size == 0:
            raise VprdbError(
                f"candidate_places and scores must be equal-length non-empty 1-D arrays "
                f"(got shapes {places.shape} and {scores.shape})"
            )
        if not np.issubdtype(places.dtype, np.integer):
            raise VprdbError(f"candidate_places must be integer place indices (got dtype {places.dtype})")
        if places.min() < 0 or places.max() >= self.num_places:
            raise VprdbError(f"candidate_places must lie in 0..{self.num_places - 1}")
        if np.unique(places).size != places.size:
            raise VprdbError("candidate_places must be distinct")
        if not (np.isfinite(scores).all() and (scores >= 0).all()):
            raise VprdbError("scores must be finite and >= 0")
        return places, scores
