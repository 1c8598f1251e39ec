"""The causal place filter on synthetic streams with known ground truth and noisy matching scores."""

from __future__ import annotations

import numpy as np
import pytest

from vprdb.config import SequenceSettings
from vprdb.errors import VprdbError
from vprdb.sequence import AlignedFilter, PlaceFilter

TOLERANCE = 2  # places along the chain, as GardensPoint's +-2 frames
SETTINGS = SequenceSettings()


class Route:
    """A map of one or more traverses whose place ids are shuffled against their chain order."""

    def __init__(self, lengths: list[int], seed: int = 0) -> None:
        perm = np.random.default_rng(seed).permutation(sum(lengths))
        self.traverse = np.empty(perm.size, np.int64)
        self.seq = np.empty(perm.size, np.int64)
        start = 0
        self.ids = []
        for t, n in enumerate(lengths):
            ids = perm[start : start + n]
            self.traverse[ids], self.seq[ids] = t, np.arange(n) * 10  # gaps in seq_index are fine
            self.ids.append(ids)
            start += n
        self.size = perm.size

    def place(self, traverse: int, i: int) -> int:
        return int(self.ids[traverse][i])

    def correct(self, answer: int, traverse: int, i: int) -> bool:
        return self.traverse[answer] == traverse and abs(self.seq[answer] // 10 - i) <= TOLERANCE


def noisy_frame(route: Route, truth: int, rng: np.random.Generator, c: int = 20):
    """A shortlist like retrieval + matching gives: the truth often scores high, decoys sometimes do.

    Scores follow inliers / keypoints at ~2k keypoints a side: chance ~0.004, a right night match
    0.015-0.04. The truth is in the shortlist 90% of the time and scores like a right match 60% of
    that; a random wrong candidate scores like a right match 30% of the time.
    """
    others = rng.choice(np.delete(np.arange(route.size), truth), c, replace=False)
    places = others.copy()
    scores = 0.004 + rng.exponential(0.002, c)
    if rng.random() < 0.9:
        places[0] = truth
        if rng.random() < 0.6:
            scores[0] = rng.uniform(0.015, 0.04)
    if rng.random() < 0.3:
        scores[1] = rng.uniform(0.015, 0.04)
    order = rng.permutation(c)
    return places[order], scores[order]


def run(
    route: Route,
    truth: list[tuple[int, int]],
    settings=SETTINGS,
    seed: int = 1,
    frame=noisy_frame,
    filt: PlaceFilter | None = None,
):
    """Feed a stream of (traverse, index) truths, each frame's shortlist made by `frame`, to `filt` (a
    fresh filter when not given); return the steps and per-frame correctness."""
    rng = np.random.default_rng(seed)
    filt = PlaceFilter(route.traverse, route.seq, settings) if filt is None else filt
    steps, seq_ok, frame_ok = [], [], []
    for traverse, i in truth:
        step = filt.update(*frame(route, route.place(traverse, i), rng))
        steps.append(step)
        seq_ok.append(route.correct(step.answer, traverse, i))
        frame_ok.append(route.correct(step.frame_place, traverse, i))
    return steps, np.array(seq_ok), np.array(frame_ok)


def forward(start: int, stop: int, speed: int = 1, traverse: int = 0) -> list[tuple[int, int]]:
    return [(traverse, i) for i in range(start, stop, speed)]


def recovery(ok: np.ndarray, since: int) -> int:
    """Frames from `since` until the answer is right three frames running."""
    return next(t for t in range(since, ok.size) if ok[t : t + 3].all()) - since


SEEDS = range(5)
# Frames a kidnapped or freshly started stream may take to be found. The score-over-median likelihood
# does not penalise the old track's unlisted places, so only the new place's informative frames (54% of
# this stream's) move mass: measured over 20 seeds, median 7-12 and worst 20 frames.
RECOVERY_FRAMES = 25


def test_filter_beats_single_frame_on_a_noisy_forward_stream():
    route = Route([300])
    runs = [run(route, forward(0, 300), seed=seed) for seed in SEEDS]
    seq = np.mean([seq_ok.mean() for _, seq_ok, _ in runs])
    frame = np.mean([frame_ok.mean() for _, _, frame_ok in runs])
    assert frame < 0.6  # the stream is genuinely hard frame by frame (measured 0.47)
    assert seq >= 0.9  # measured 0.93
    assert seq - frame >= 0.3


@pytest.mark.parametrize(
    ("name", "truth"),
    [
        ("twice the map rate", forward(0, 300, speed=2)),
        ("reversed", [(0, i) for i in range(299, -1, -1)]),
        ("stopping for 60 frames", forward(50, 100) + [(0, 100)] * 60 + forward(100, 150)),
    ],
)
def test_filter_follows_streams_of_other_speeds(name, truth):
    route = Route([300])
    for seed in SEEDS:
        _, seq_ok, frame_ok = run(route, truth, seed=seed)
        assert seq_ok[10:].mean() >= 0.75, f"{name}, seed {seed}"
        assert seq_ok.mean() >= frame_ok.mean() + 0.25, f"{name}, seed {seed}"


def test_filter_holds_a_stopped_stream_in_place():
    route = Route([300])
    truth = forward(50, 100) + [(0, 100)] * 60
    for seed in SEEDS:
        _, seq_ok, _ = run(route, truth, seed=seed)
        assert seq_ok[50:].mean() >= 0.9, f"seed {seed}"


def test_filter_recovers_within_a_few_frames_after_a_kidnapping():
    route = Route([400])
    truth = forward(20, 120) + forward(280, 380)
    for seed in SEEDS:
        steps, seq_ok, _ = run(route, truth, seed=seed)
        assert seq_ok[20:100].mean() >= 0.85
        frames = recovery(seq_ok, 100)
        assert frames <= RECOVERY_FRAMES, f"seed {seed}: recovered after {frames} frames"
        assert any(s.jumped for s in steps[100 : 100 + frames + 1])
        assert seq_ok[100 + frames :].mean() >= 0.85


def test_a_stream_that_starts_mid_route_is_found_quickly():
    route = Route([300])
    for seed in SEEDS:
        _, seq_ok, _ = run(route, forward(150, 250), seed=seed)
        frames = recovery(seq_ok, 0)
        assert frames <= RECOVERY_FRAMES, f"seed {seed}: found after {frames} frames"
        assert seq_ok[frames:].mean() >= 0.85


def test_a_stream_starting_at_a_chain_end_is_not_pulled_back_onto_it():
    """Neighbours within 4 places match nearly as well as the true one (0.01 less a place away), as
    overlapping street frames do. Moves clamped at the chain end stacked the fast backward hypotheses
    onto place 0, which then held frames 3-5 (the demo showed it)."""
    route = Route([60])
    filt = PlaceFilter(route.traverse, route.seq, SETTINGS)
    for i in range(10):
        near = list(range(max(0, i - 4), i + 5))
        far = [j for j in range(20, 60) if abs(j - i) > 4][: 20 - len(near)]
        places = np.array([route.place(0, j) for j in near + far])
        scores = np.r_[[0.1 - 0.01 * abs(j - i) for j in near], np.full(len(far), 0.02)]
        step = filt.update(places, scores)
        assert route.correct(step.answer, 0, i), f"frame {i}: answer {route.seq[step.answer] // 10}"


def test_motion_stays_within_a_traverse():
    route = Route([5, 5])
    exact = SequenceSettings(jump_probability=0.0, unlisted_likelihood=1e-12)
    filt = PlaceFilter(route.traverse, route.seq, exact)
    end_of_first = route.place(0, 4)
    filt.update(np.array([end_of_first]), np.array([1.0]))
    everything = np.arange(route.size)
    filt.update(everything, np.ones(route.size))  # an uninformative frame: the posterior is the prior
    belief = filt.belief
    # From the chain's last place the stream waits there or moves back 1..3 (+-1 slip): never onto
    # traverse 1, and never past where speed 3 plus one slip reaches.
    assert belief[route.ids[1]].sum() < 1e-9
    np.testing.assert_allclose(belief[route.ids[0]].sum(), 1.0)
    assert belief[route.ids[0][4]] > belief[route.ids[0][0]] > 0


def test_a_kidnapping_across_traverses_is_recovered():
    route = Route([200, 200], seed=3)
    truth = forward(10, 110, traverse=1) + forward(50, 150, traverse=0)
    for seed in SEEDS:
        steps, seq_ok, _ = run(route, truth, seed=seed)
        assert seq_ok[10:100].mean() >= 0.85
        frames = recovery(seq_ok, 100)
        assert frames <= RECOVERY_FRAMES, f"seed {seed}: recovered after {frames} frames"
        assert any(s.jumped for s in steps[100 : 100 + frames + 1])
        assert seq_ok[100 + frames :].mean() >= 0.85


def motion_one_state_at_a_time(belief: np.ndarray, chains, settings: SequenceSettings) -> np.ndarray:
    """The motion model as the module docstring states it, state by state: speed change (the extreme
    speeds reflect), a move by the speed (past a chain end: dropped), a slip of one place either way
    (past an end: stays), and the uniform jump."""
    rows, n = belief.shape
    k, c, slip, j = settings.max_speed, settings.speed_change, settings.slip, settings.jump_probability
    mixed = (1.0 - c) * belief
    for r in range(rows):
        for neighbour in (r - 1, r + 1):
            mixed[min(max(neighbour, 0), rows - 1)] += 0.5 * c * belief[r]
    moved = np.zeros_like(belief)
    slipped = np.zeros_like(belief)
    for r in range(rows):
        speed = r - k
        for i in range(n):
            if -chains.before[i] <= speed <= chains.after[i]:
                moved[r, i + speed] += mixed[r, i]
        for i in range(n):
            for step in (-1, 1):
                to = i + int(np.clip(step, -chains.before[i], chains.after[i]))
                slipped[r, to] += 0.5 * slip * moved[r, i]
    return (1.0 - j) * ((1.0 - slip) * moved + slipped) + j / belief.size


@pytest.mark.parametrize("seed", range(12))
def test_the_motion_prior_moves_each_state_as_the_model_says(seed):
    from vprdb.sequence import build_chains, build_moves, predict, prior_work

    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, 9, rng.integers(1, 4))  # chains shorter than the speeds too
    route = Route([int(n) for n in lengths], seed)
    settings = SequenceSettings(
        max_speed=int(rng.integers(0, 4)), slip=float(rng.choice([0.0, 0.2])), speed_change=0.3
    )
    chains = build_chains(route.traverse, route.seq)
    belief = rng.random((2 * settings.max_speed + 1, route.size))
    belief /= belief.sum()
    expected = motion_one_state_at_a_time(belief, chains, settings)
    moves = build_moves(chains, settings.max_speed)
    np.testing.assert_allclose(predict(belief, moves, settings), expected, rtol=1e-12, atol=1e-18)
    # into given arrays, as the filter calls it every frame: the same prior, the belief untouched
    before = belief.copy()
    out = np.full_like(belief, np.nan)
    work = [tuple(np.full_like(w, 7.0) for w in lane) for lane in prior_work(belief.shape, belief.dtype)]
    np.testing.assert_allclose(predict(belief, moves, settings, out, work), expected, rtol=1e-12, atol=1e-18)
    np.testing.assert_array_equal(belief, before)
    # made a few columns at a time, with blocks that start and end anywhere on the chains, in one
    # thread or shared between two: bit for bit
    for block in (1, 2, 3, 5):
        for lanes in (1, 2):
            work = prior_work(belief.shape, belief.dtype, block, lanes)
            np.testing.assert_array_equal(predict(belief, moves, settings, work=work, block=block), out)


def test_a_flat_motion_model_reduces_to_the_single_frame_answer():
    route = Route([300])
    steps, seq_ok, frame_ok = run(route, forward(0, 300), SequenceSettings(jump_probability=1.0))
    assert all(s.place == s.frame_place and s.answer == s.frame_place for s in steps)
    np.testing.assert_array_equal(seq_ok, frame_ok)


def test_a_settled_track_is_trusted_and_a_fresh_filter_is_not():
    route = Route([300])
    steps, _, _ = run(route, forward(0, 300))
    assert steps[0].trusted == "frame" or steps[0].mass >= SETTINGS.trust_mass
    assert np.mean([s.trusted == "sequence" for s in steps[20:]]) >= 0.9
    assert all(0.0 < s.mass <= 1.0 + 1e-12 for s in steps)


def test_reset_makes_the_belief_uniform():
    route = Route([100, 50])
    rng = np.random.default_rng(0)
    filt = PlaceFilter(route.traverse, route.seq, SETTINGS)
    for i in range(20):
        filt.update(*noisy_frame(route, route.place(0, i), rng))
    assert filt.belief.max() > 10 / route.size
    np.testing.assert_allclose(filt.belief.sum(), 1.0)
    filt.reset()
    np.testing.assert_allclose(filt.belief, 1 / route.size, rtol=1e-6)  # float32 states
    assert not filt.update(*noisy_frame(route, route.place(1, 40), rng)).jumped


@pytest.mark.parametrize(
    ("places", "scores", "reason"),
    [
        (np.array([0, 10]), np.array([0.1, 0.2]), "0..9"),
        (np.array([1, 1]), np.array([0.1, 0.2]), "distinct"),
        (np.array([1, 2]), np.array([0.1, -0.2]), ">= 0"),
        (np.array([1, 2]), np.array([0.1]), "equal-length"),
        (np.array([0.5]), np.array([0.1]), "integer"),
    ],
)
def test_bad_shortlists_are_refused_with_the_reason(places, scores, reason):
    filt = PlaceFilter(np.zeros(10, int), np.arange(10))
    with pytest.raises(VprdbError, match=reason):
        filt.update(places, scores)


@pytest.mark.parametrize("aligned", [False, True])
def test_an_untrusted_track_answers_the_frames_own_answer_not_its_top_score(aligned):
    # the query ranks by a fused score and feeds the filter the paper's: an untrusted track must give the
    # query's own top-1 back, not the candidate of highest paper score
    seq = np.arange(300)
    filt = AlignedFilter(seq) if aligned else PlaceFilter(np.zeros(300, int), seq)
    places, scores = np.array([70, 20, 150]), np.array([0.1, 0.3, 0.2])
    assert filt.update(places, scores).answer == 20  # no answer given: the top-scoring candidate
    filt.reset()
    step = filt.update(places, scores, frame_answer=70)
    assert step.trusted == "frame" and step.frame_place == 70 and step.answer == 70
    for wrong in (3, -1, 20.0, True):
        with pytest.raises(VprdbError, match="frame_answer must be one of candidate_places"):
            filt.update(places, scores, frame_answer=wrong)


def test_out_of_range_settings_are_refused():
    with pytest.raises(VprdbError, match="jump_probability"):
        PlaceFilter(np.zeros(10, int), np.arange(10), SequenceSettings(jump_probability=1.5))
    with pytest.raises(VprdbError, match="unlisted_likelihood"):
        PlaceFilter(np.zeros(10, int), np.arange(10), SequenceSettings(unlisted_likelihood=0.0))
    with pytest.raises(VprdbError, match="slip"):
        PlaceFilter(np.zeros(10, int), np.arange(10), SequenceSettings(slip=-0.1))


def run_pruned(route: Route, truth: list[tuple[int, int]], settings=SETTINGS, seed: int = 1):
    """As `run`, verifying only the candidates the filter finds plausible (as `query --sequence` does).

    Retrieval ranks the truth among its first five when it is listed; the others are left out.
    """
    rng = np.random.default_rng(seed)
    filt = PlaceFilter(route.traverse, route.seq, settings)
    seq_ok, verified = [], []
    for traverse, i in truth:
        places, scores = noisy_frame(route, route.place(traverse, i), rng)
        order = np.argsort(places != route.place(traverse, i), kind="stable")  # the truth first ...
        order[:5] = rng.permutation(order[:5])  # ... somewhere among the first five
        places, scores = places[order], scores[order]
        keep = filt.plausible(places)
        verified.append(keep.mean())
        step = filt.update(places[keep], scores[keep])
        seq_ok.append(route.correct(step.answer, traverse, i))
    return np.array(seq_ok), np.array(verified)


def test_a_fresh_filter_verifies_every_candidate_and_a_settled_one_only_those_near_its_track():
    route = Route([300])
    filt = PlaceFilter(route.traverse, route.seq, SETTINGS)
    places = np.array([route.place(0, i) for i in (200, 10, 250, 150, 120, 52, 155)])
    assert filt.plausible(places).all()  # uniform belief: nothing to go by
    rng = np.random.default_rng(0)
    for i in range(30, 50):
        filt.update(
            np.array([route.place(0, i), *rng.choice(route.size, 5, replace=False)]),
            np.r_[1.0, 0.1 * np.ones(5)],
        )
    # the track is at 50 next: the first five by retrieval, and those within reach of 50
    assert filt.plausible(places).tolist() == [True, True, True, True, True, True, False]
    assert PlaceFilter(route.traverse, route.seq, SequenceSettings(verify_reach=None)).plausible(places).all()


def test_verifying_only_plausible_candidates_keeps_the_track_and_still_recovers_from_a_kidnapping():
    route = Route([400])
    truth = forward(20, 120) + forward(280, 380)
    for seed in SEEDS:
        seq_ok, verified = run_pruned(route, truth, seed=seed)
        assert seq_ok[20:100].mean() >= 0.85, f"seed {seed}"
        frames = recovery(seq_ok, 100)
        assert frames <= RECOVERY_FRAMES, f"seed {seed}: recovered after {frames} frames"
        assert seq_ok[100 + frames :].mean() >= 0.85
        assert verified[20:100].mean() <= 0.5, f"seed {seed}: verified {verified[20:100].mean():.2f}"


@pytest.mark.parametrize(
    ("name", "value"), [("verify_reach", -1), ("verify_first", 0), ("verify_first", 2.5)]
)
def test_out_of_range_pruning_settings_are_refused_by_name(name, value):
    with pytest.raises(VprdbError, match=name):
        PlaceFilter(np.zeros(10, int), np.arange(10), SequenceSettings(**{name: value}))


def aligned_stream(route: Route, filt, frames: range, seed: int) -> np.ndarray:
    """Frames whose true place shows up as either traverse's copy of it (a night query that matches
    day_left on one frame and day_right on the next); correct: the answer's spot within tolerance."""
    rng = np.random.default_rng(seed)
    ok = []
    for i in frames:
        step = filt.update(*noisy_frame(route, route.place(int(rng.integers(2)), i), rng))
        ok.append(abs(route.seq[step.answer] // 10 - i) <= TOLERANCE)
    return np.array(ok)


def test_aligned_traverses_add_evidence_to_one_track_instead_of_splitting_it():
    route = Route([200, 200], seed=5)
    chains, aligned = [], []
    for seed in SEEDS:
        chains.append(aligned_stream(route, PlaceFilter(route.traverse, route.seq), range(20, 180), seed))
        aligned.append(aligned_stream(route, AlignedFilter(route.seq), range(20, 180), seed))
    chains_ok, aligned_ok = np.mean(chains), np.mean(aligned)
    assert aligned_ok >= 0.9 and aligned_ok > chains_ok + 0.05, (aligned_ok, chains_ok)


def test_an_aligned_filter_over_one_traverse_is_the_place_filter():
    route = Route([120])
    plain, aligned = PlaceFilter(route.traverse, route.seq), AlignedFilter(route.seq)
    rng = np.random.default_rng(2)
    for i in range(100):
        frame = noisy_frame(route, route.place(0, i), rng)
        np.testing.assert_array_equal(plain.plausible(frame[0]), aligned.plausible(frame[0]))
        assert plain.update(*frame) == aligned.update(*frame)
    np.testing.assert_allclose(plain.belief, aligned.belief)


def test_a_settled_aligned_track_verifies_both_copies_of_its_spot_and_no_far_place():
    route = Route([100, 100], seed=4)
    filt = AlignedFilter(route.seq)
    for i in range(31):  # the stream walks the route, matched on one traverse or the other
        far = [route.place(0, j) for j in range(50, 68)]
        filt.update(np.array([route.place(i % 2, i), *far]), np.r_[0.03, np.full(len(far), 0.004)])
    first = [route.place(t, j) for t in (0, 1) for j in (28, 29, 30)][: SETTINGS.verify_first]
    rest = [route.place(0, 80), route.place(0, 31), route.place(1, 31), route.place(1, 90)]
    keep = filt.plausible(np.array(first + rest))
    assert keep[: len(first)].all()  # the first by retrieval are always verified
    assert keep[len(first) :].tolist() == [False, True, True, False]  # spot 31 on either traverse
    assert filt.within_reach(route.place(0, 30), route.place(1, 31))
    assert not filt.within_reach(route.place(0, 30), route.place(1, 60))


def stream_frame(route: Route, truth: int, rng: np.random.Generator, c: int = 20):
    """A shortlist like a real stream's: the truth's neighbours on the route verify too, a little weaker
    (consecutive frames look alike); the truth fails to verify 20% of the time, a decoy scores like a
    right match 30% of the time."""
    i = route.seq[truth] // 10
    near = [route.place(0, i + d) for d in (-1, 1, -2, 2) if 0 <= i + d < route.size]
    pool = np.setdiff1d(np.arange(route.size), [truth, *near])
    places = np.r_[truth, near, rng.choice(pool, c - 1 - len(near), replace=False)]
    scores = 0.004 + rng.exponential(0.002, c)
    scores[0] = rng.uniform(0.015, 0.04)
    scores[1 : 1 + len(near)] = scores[0] * rng.uniform(0.5, 0.95, len(near))
    if rng.random() < 0.3:
        scores[-1] = rng.uniform(0.015, 0.04)
    if rng.random() < 0.2:
        scores[0] = 0.004
    order = rng.permutation(c)
    return places[order], scores[order]


def run_stream(route: Route, speed: int, seed: int) -> tuple[PlaceFilter, np.ndarray, np.ndarray]:
    """`run` of a stream along traverse 0 at `speed` places a frame, with real-stream shortlists; the
    filter is returned too."""
    filt = PlaceFilter(route.traverse, route.seq, SETTINGS)
    truth = forward(0, route.size, speed)
    _, seq_ok, frame_ok = run(route, truth, seed=seed, frame=stream_frame, filt=filt)
    return filt, seq_ok, frame_ok


def test_a_stream_one_place_a_frame_faster_than_the_motion_model_is_followed_not_lagged():
    # max_speed 3 against 4 places a frame (a camera at a quarter of the map's frame rate): the track ran
    # at speed 3 plus slips and fell behind while trusting itself, below the single frames (0.79-0.83
    # against 0.81-0.87 here); its speeds now widen to 6
    route = Route([1200])
    for seed in SEEDS:
        filt, seq_ok, frame_ok = run_stream(route, 4, seed)
        assert filt.speeds == 2 * SETTINGS.max_speed, f"seed {seed}"
        assert seq_ok[20:].mean() >= 0.95 and seq_ok.mean() >= frame_ok.mean() + 0.1, f"seed {seed}"
        filt.reset()
        assert filt.speeds == SETTINGS.max_speed


@pytest.mark.parametrize("speed", [1, 2])
def test_a_stream_within_the_motion_model_keeps_its_speeds(speed):
    route = Route([600])
    for seed in SEEDS:
        filt, seq_ok, _ = run_stream(route, speed, seed)
        assert filt.speeds == SETTINGS.max_speed and seq_ok[20:].mean() >= 0.95, f"seed {seed}"


def test_a_stream_far_faster_than_the_motion_model_answers_as_its_frames_do():
    # 6 places a frame: no track forms, so nothing widens, and the answers are the frames' own
    route = Route([1200])
    for seed in SEEDS:
        filt, seq_ok, frame_ok = run_stream(route, 6, seed)
        assert filt.speeds == SETTINGS.max_speed
        assert seq_ok.mean() >= frame_ok.mean() - 0.03, f"seed {seed}"
