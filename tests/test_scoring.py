"""Ranking a verified shortlist: the paper's score, the fused score, and the map's own calibration."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from conftest import run_cli
from mapcheck import edit_duckdb

from vprdb import scoring
from vprdb.config import QuerySettings, map_settings
from vprdb.errors import VprdbError
from vprdb.images import decode_image, to_working
from vprdb.pipeline import Ingestor, Localizer, measure_calibration, refresh_calibration
from vprdb.pipeline.components import build_matcher
from vprdb.sources import open_source
from vprdb.store import MapStore
from vprdb.synthetic import StreetConfig, write_demo

C = 20


def noisy_shortlist(rng: np.random.Generator, chance_inliers: float) -> tuple[np.ndarray, np.ndarray]:
    """A shortlist whose right place is first by global distance and whose inliers are all chance.

    The repetitive-corridor case: every place verifies about as well as the right one, so the inliers
    carry no information and only the global order does.
    """
    distances = np.sort(rng.uniform(0.9, 1.3, C))
    distances[0] -= 0.15  # the right place stands out globally
    return rng.poisson(chance_inliers, C), distances


def test_the_paper_score_is_inliers_over_both_keypoint_counts():
    assert np.allclose(scoring.paper_score([10, 0, 5], 100, [100, 0, 0]), [10 / 200, 0.0, 5 / 100])
    assert scoring.paper_score([0], 0, [0])[0] == 0.0


def test_verification_no_better_than_the_maps_wrong_pairs_leaves_the_global_order_standing():
    rng = np.random.default_rng(0)
    # The map's wrong pairs (same condition) verify with ~100 inliers; a night query's candidates, all
    # by chance, with ~60: nothing in the shortlist verifies better than a wrong place of the map does.
    calibration = scoring.calibrate(rng.poisson(100.0, 300))
    paper_right = fused_right = 0
    for _ in range(200):
        inliers, distances = noisy_shortlist(rng, chance_inliers=60.0)
        paper = scoring.paper_score(inliers, 2048, np.full(C, 2048))
        paper_right += scoring.rank_order(paper)[0] == 0
        fused_right += scoring.rank_order(scoring.fused_score(inliers, distances, calibration))[0] == 0
    assert paper_right < 40  # the paper picks whichever wrong place verified best by chance
    assert fused_right == 200
    assert scoring.verification_gate(inliers, calibration) == 0.0


def test_without_a_calibration_the_gate_is_open_for_any_verified_inlier():
    assert scoring.verification_gate(np.array([0, 3, 1]), scoring.NEUTRAL) == 1.0
    assert scoring.verification_gate(np.zeros(5), scoring.NEUTRAL) == 0.0


def test_decisive_verification_overrides_the_global_order():
    rng = np.random.default_rng(1)
    calibration = scoring.calibrate(rng.poisson(10.0, 300))
    for _ in range(100):
        inliers, distances = rng.poisson(10.0, C), np.sort(rng.uniform(0.9, 1.3, C))
        right = int(rng.integers(1, C))
        inliers[right] = 150
        assert scoring.rank_order(scoring.fused_score(inliers, distances, calibration))[0] == right


def test_a_map_whose_wrong_pairs_verify_well_needs_more_inliers_to_be_convinced():
    inliers = np.full(C, 60)
    inliers[7] = 120
    quiet = scoring.calibrate(np.random.default_rng(2).poisson(10.0, 300))
    noisy = scoring.Calibration(
        level=float(np.log1p(80.0)), spread=1.0, floor=float(np.log1p(150.0)), pairs=300
    )
    assert scoring.local_evidence(inliers, noisy)[7] < scoring.local_evidence(inliers, quiet)[7] / 2
    assert scoring.verification_gate(inliers, noisy) < 1.0 == scoring.verification_gate(inliers, quiet)


def test_a_selection_that_keeps_few_keypoints_meets_a_chance_level_lowered_as_much():
    rng = np.random.default_rng(3)
    # Wrong pairs of the map verify with ~30 inliers over all 2048 keypoints of a place (a fundamental
    # matrix's chance consensus); an ES+PS selection keeps 500 of them, so its wrong candidates verify
    # with ~7 and its right one, global rank 12, with 25: below the full-keypoint level, far above its own.
    calibration = scoring.calibrate(rng.poisson(30.0, 300), np.full(300, 2048))
    kept = np.full(C, 500)
    right_first = 0
    for _ in range(100):
        inliers, distances = rng.poisson(30.0 * 500 / 2048, C), np.sort(rng.uniform(0.9, 1.3, C))
        inliers[12] = 25
        assert scoring.verification_gate(inliers, calibration) == 0.0  # unscaled: the gate stays shut
        assert scoring.verification_gate(inliers, calibration, kept) == 1.0
        right_first += (
            scoring.rank_order(scoring.fused_score(inliers, distances, calibration, n_ref=kept))[0] == 12
        )
    assert right_first == 100
    # all keypoints kept: the level is the calibration's own
    assert scoring.chance_level(calibration, np.full(C, 2048)) == pytest.approx(calibration.level)


def test_a_calibration_stored_without_its_keypoints_ranks_as_before():
    record = {"level": float(np.log1p(30.0)), "spread": 0.2, "floor": float(np.log1p(40.0)), "pairs": 120}
    legacy = scoring.Calibration.from_dict(record)
    assert legacy.keypoints == 0.0
    assert scoring.chance_level(legacy, np.full(C, 500)) == legacy.level


def test_flat_shortlists_and_tiny_ones_give_finite_scores_in_retrieval_order():
    distances = np.linspace(1.0, 1.4, C)
    assert list(scoring.rank_order(scoring.fused_score(np.full(C, 10), distances))) == list(range(C))
    two = scoring.fused_score(np.array([3, 9]), np.array([1.0, 1.1]))
    assert np.all(np.isfinite(two)) and list(scoring.rank_order(two)) == [0, 1]
    assert scoring.calibrate(np.array([])) == scoring.NEUTRAL


def test_a_calibration_round_trips_through_json():
    calibration = scoring.calibrate(np.array([5, 9, 11, 300, 7]), np.array([2048, 2000, 1990, 2048, 1500]))
    again = scoring.Calibration.from_dict(json.loads(json.dumps(calibration.as_dict())))
    assert again == calibration and calibration.pairs == 5 and calibration.spread >= 0.15
    assert calibration.keypoints == 2000


def test_an_unknown_scoring_is_refused_by_name():
    with pytest.raises(VprdbError, match="scoring must be one of fused, paper"):
        QuerySettings(scoring="nosuch")


def test_ingest_stores_a_reproducible_calibration_of_far_wrong_pairs(street_map):
    with MapStore.open(street_map, readonly=True) as store:
        stored = store.calibration()
        again = measure_calibration(store, build_matcher(store.settings.matcher, store.settings))
    assert stored is not None and stored["pairs"] > 0
    # seeded sample, deterministic matcher; the record names what verified it, and at what size
    assert {**again.as_dict(), "verifier": "mnn-ransac:fundamental", "places": 24} == stored


def test_the_calibration_is_measured_again_once_the_map_has_grown_by_more_than_a_tenth(tmp_path):
    paths = write_demo(tmp_path, StreetConfig(seed=5, num_frames=52))
    frames = list(open_source(str(paths.reference)))
    path = tmp_path / "grown.vprdb"
    with MapStore.create(path, map_settings(position_kind="frames", max_keypoints=512)) as store:
        Ingestor(store).run(frames[:44], "reference")
        assert refresh_calibration(store).pairs == 120  # 40 anchors, 3 far places each: the full sample
        measured = store.calibration()
        assert measured["places"] == 44
        Ingestor(store).run(frames[44:48], "reference")  # 48 places: grown by 9%
        assert refresh_calibration(store) is None and store.calibration() == measured
        with store.writer() as w:  # a record stored before the map's size was
            w.set_calibration({k: v for k, v in measured.items() if k != "places"})
        assert refresh_calibration(store) is not None and store.calibration()["places"] == 48
        Ingestor(store).run(frames[48:50], "reference")
    more = tmp_path / "more"
    more.mkdir()
    for image in sorted(paths.query.iterdir())[:2]:
        (more / image.name).write_bytes(image.read_bytes())
    # 52 places: grown by 8% since 48
    proc = run_cli("ingest", str(path), str(more), "--traverse", "dusk", "--frame-positions")
    assert "scoring calibration: kept the one measured at 48 places" in proc.stderr
    with MapStore.open(path) as store:
        assert store.calibration()["places"] == 48
        Ingestor(store).run(open_source(str(paths.query)), "night")  # grown by far more than a tenth
        fresh = refresh_calibration(store)
        assert fresh is not None and store.calibration() == {
            **fresh.as_dict(),
            "verifier": "mnn-ransac:fundamental",
            "places": 104,
        }


DAMAGED_CALIBRATIONS = {
    "not JSON": '{"level": 2.1, ',
    "not an object": "[1, 2]",
    "a number": "7",
    "a key missing": '{"spread": 0.2, "floor": 3.0, "pairs": 120}',
    "a value of the wrong type": '{"level": "high", "spread": 0.2, "floor": 3.0, "pairs": 120}',
    "not finite": '{"level": NaN, "spread": 0.2, "floor": 3.0, "pairs": 120}',
}


def test_a_damaged_calibration_record_is_measured_again_by_query_and_ingest(street, street_map, tmp_path):
    # the calibration is measured from the map alone: a record edited or damaged is measured again,
    # never a traceback, and the places stay as they were
    copy = tmp_path / "copy.vprdb"
    run_cli("copy", str(street_map), str(copy))
    with MapStore.open(copy, readonly=True) as store:
        expected = scoring.Calibration.from_dict(store.calibration())
    for damage, text in DAMAGED_CALIBRATIONS.items():
        edit_duckdb(copy, f"UPDATE map_meta SET calibration = '{text}'")
        with MapStore.open(copy, readonly=True) as store:
            localizer = Localizer(store, QuerySettings())
            localizer.close()
        assert localizer.calibration == dataclasses.replace(expected, sample_inliers=7), damage
    assert "scoring calibration: its record does not read" in run_cli("info", str(copy)).stderr
    frames = sorted(street.query.iterdir())[:2]
    more = tmp_path / "more"
    more.mkdir()
    for frame in frames:
        (more / frame.name).write_bytes(frame.read_bytes())
    proc = run_cli("query", str(copy), str(more))
    assert len(proc.stdout.splitlines()) == 2 and "Traceback" not in proc.stderr
    proc = run_cli("ingest", str(copy), str(more), "--traverse", "dusk", "--frame-positions")
    assert "wrong place pairs of the map verify with up to" in proc.stderr
    with MapStore.open(copy, readonly=True) as store:
        assert store.calibration()["places"] == store.place_count() == 26
    info = json.loads(run_cli("info", str(copy), "--json").stdout)["calibration"]
    assert info == {**info, "state": "measured", "places": 26, "verifier": "mnn-ransac:fundamental"}


def test_a_query_ranks_by_a_calibration_its_own_verifier_measured(street_map, tmp_path):
    # chance consensus differs by verifier (a fundamental matrix collects more random matches than a
    # homography): a calibration measured with another one would misjudge every inlier count
    copy = tmp_path / "copy.vprdb"
    run_cli("copy", str(street_map), str(copy))
    legacy = {"level": 1.25, "spread": 0.5, "floor": 2.0, "pairs": 7}  # stored before verifiers were named
    with MapStore.open(copy) as store:
        stored = scoring.Calibration.from_dict(store.calibration())
        with store.writer() as w:
            w.set_calibration(legacy)
    with MapStore.open(copy, readonly=True) as store:
        localizers = {
            e: Localizer(store, QuerySettings(estimator=e)) for e in (None, "ransac", "usac_accurate")
        }
        usac = measure_calibration(
            store, build_matcher(store.settings.matcher, store.settings, "usac_accurate")
        )
        for localizer in localizers.values():
            localizer.close()
    legacy_ransac = dataclasses.replace(scoring.Calibration.from_dict(legacy), sample_inliers=4)
    assert localizers["ransac"].calibration == legacy_ransac  # the paper's RANSAC, its 4-point sample
    assert localizers[None].calibration == stored  # measured afresh, as ingest had stored it
    assert localizers["usac_accurate"].calibration == usac != stored


def test_vprdb_calibrate_measures_a_map_that_has_none(street_map, tmp_path):
    copy = tmp_path / "copy.vprdb"
    run_cli("copy", str(street_map), str(copy))
    with MapStore.open(copy) as store:
        expected = store.calibration()
        with store.writer() as w:
            w.set_calibration(None)
    proc = run_cli("calibrate", str(copy))
    assert "wrong place pairs of the map verify with up to" in proc.stderr
    with MapStore.open(copy, readonly=True) as store:
        assert store.calibration() == expected


def test_the_paper_option_ranks_by_the_paper_score_alone(street_map, street):
    image = to_working(decode_image(sorted(street.query.glob("*.jpg"))[5].read_bytes(), "q"))
    with MapStore.open(street_map, readonly=True) as store:
        localizer = Localizer(store, QuerySettings(scoring="paper"))
        try:
            result = localizer.localize(image)
        finally:
            localizer.close()
    scores = [c.score for c in result.candidates]
    assert scores == [c.paper_score for c in result.candidates]
    for c in result.candidates:
        assert c.paper_score == pytest.approx(c.inliers / (result.query_keypoints + c.kept_keypoints))
    order = sorted(result.candidates, key=lambda c: -c.score)  # stable: ties keep retrieval order
    assert [c.place_id for c in order] == [c.place_id for c in result.candidates]


def test_confidence_grows_with_how_far_the_answer_stands_out_of_its_shortlist_and_of_chance():
    cal = scoring.Calibration(level=np.log1p(10), spread=0.5, floor=np.log1p(25), pairs=120)
    by_fused = [scoring.answer_confidence(f, 60, cal) for f in (-5.0, 0.0, 5.0, 20.0, 60.0)]
    by_inliers = [scoring.answer_confidence(8.0, n, cal) for n in (0, 10, 40, 200, 2000)]
    for values in (by_fused, by_inliers):
        assert all(0.0 <= v <= 1.0 for v in values)
        assert values == sorted(values) and values[-1] - values[0] > 0.5
    # the same inliers convince less on a map whose wrong pairs verify well
    noisy = scoring.Calibration(level=np.log1p(100), spread=0.5, floor=np.log1p(200), pairs=120)
    assert scoring.answer_confidence(8.0, 120, noisy) < scoring.answer_confidence(8.0, 120, cal)
    assert np.isfinite(scoring.answer_confidence(1e9, 1e9, cal))
    # without a calibration the inliers have no scale and do not count
    assert scoring.answer_confidence(8.0, 5, scoring.NEUTRAL) == scoring.answer_confidence(
        8.0, 5000, scoring.NEUTRAL
    )


def test_a_trusted_sequence_answer_adds_the_frames_confidence_only_where_the_frame_agrees():
    assert scoring.sequence_confidence(0.6, 0.5, trusted=True, agrees=True) == pytest.approx(0.8)
    assert scoring.sequence_confidence(0.6, 0.5, trusted=True, agrees=False) == pytest.approx(0.6)
    assert scoring.sequence_confidence(0.1, 0.7, trusted=False, agrees=True) == pytest.approx(0.7)


def test_candidates_built_from_their_inliers_alone_rank_by_them(street_map):
    # replays (benchmarks/bench_ransac.py) build candidates from inlier counts: the fused ranking must
    # read those counts, not fall back to the global order
    from vprdb.pipeline.query import Candidate

    with MapStore.open(street_map, readonly=True) as store:
        localizer = Localizer(store)
        try:
            shortlist = [
                Candidate(p, 0.5 + 0.05 * p, inliers=400 if p == 7 else 5 + p % 3) for p in range(10)
            ]
            ranked = localizer.rank(shortlist)
        finally:
            localizer.close()
    assert ranked[0].place_id == 7


def test_verification_stops_at_the_first_step_where_a_candidate_is_decisive():
    calibration = scoring.calibrate(np.random.default_rng(4).poisson(30.0, 300), np.full(300, 2048))
    kept = np.full(C, 2048)
    chance = np.full(C, 30)
    decisive = chance.copy()
    decisive[10] = 400  # eleventh by retrieval: seen in the step that verifies the 11th and 12th
    assert scoring.verified_count(decisive, calibration, kept, 8.0, first=8, step=2) == 12
    assert scoring.verified_count(chance, calibration, kept, 8.0, first=8, step=2) == C
    decisive[0] = 400  # decisive within the first 8: those are always verified
    assert scoring.verified_count(decisive, calibration, kept, 8.0, first=8, step=2) == 8
    # a map without a calibration has no scale for chance: everything is verified
    assert scoring.verified_count(decisive, scoring.NEUTRAL, kept, 8.0, first=8, step=2) == C


def test_a_single_frame_query_stops_where_evaluation_says_it_does(street_map, street):
    from vprdb.evaluate.collect import ranked_as_queried

    paths = sorted(street.query.glob("*.jpg"))[::3]
    images = [to_working(decode_image(p.read_bytes(), p.name)) for p in paths]
    # a low bar, so that the street's verifications are decisive early
    # ES+PS: the candidates keep different numbers of keypoints, which set the chance level
    settings = QuerySettings(mode="es+ps", decisive_z=1.0, min_verified=4)
    with MapStore.open(street_map, readonly=True) as store:
        stopping = Localizer(store, settings)
        full = Localizer(store, dataclasses.replace(settings, decisive_z=None))
        read: list[int] = []
        reads_keypoints = store.keypoints

        def keypoints(place_ids, kept=None):
            read.extend(int(p) for p in place_ids)
            return reads_keypoints(place_ids, kept)

        store.keypoints = keypoints
        try:
            stopped_counts = []
            for image in images:
                read.clear()
                result = stopping.localize(image)
                # a stop reads the keypoints of the candidates it verifies, never those it leaves out
                assert set(read) <= {c.place_id for c in result.candidates}
                every = full.localize(image)
                assert len(every.candidates) == settings.top_c  # without the stop, all are verified
                ranked, verified = ranked_as_queried(
                    stopping, sorted(every.candidates, key=lambda c: c.global_distance)
                )
                count = len(every.candidates) if verified is None else verified
                assert len(result.candidates) == count >= 4
                assert result.best.place_id == ranked[0].place_id
                # the unverified count in the shortlist's statistics the same way on both paths
                assert result.confidence == pytest.approx(stopping.confidence(ranked[:count]))
                stopped_counts.append(count)
        finally:
            stopping.close()
            full.close()
    assert min(stopped_counts) < settings.top_c  # the stop did cut some shortlists


def record_keypoint_reads(store: MapStore) -> list[list[int]]:
    """The place ids of each keypoint read the store makes from now on (the reads themselves happen)."""
    read: list[list[int]] = []
    reads_keypoints = store.keypoints

    def keypoints(place_ids, kept=None):
        read.append([int(p) for p in place_ids])
        return reads_keypoints(place_ids, kept)

    store.keypoints = keypoints
    return read


def test_a_frame_verifying_every_candidate_reads_them_ahead_and_answers_as_reading_them_at_once(
    street_map, street
):
    """The sequence filter's path (every plausible candidate verified): its two reads, the second while
    the first step is matched, give the answer of reading and verifying the whole shortlist in one."""
    paths = sorted(street.query.glob("*.jpg"))[::6]
    # steps of 4 and 6; no cache, so that every frame reads all its candidates
    settings = QuerySettings(mode="es+ps", top_c=10, min_verified=4, cache_places=0)
    with MapStore.open(street_map, readonly=True) as store:
        localizer = Localizer(store, settings)
        read = record_keypoint_reads(store)
        try:
            for path in paths:
                image = to_working(decode_image(path.read_bytes(), path.name))
                read.clear()
                result = localizer.localize(image, plausible=lambda ids: np.ones(len(ids), bool))
                assert [len(r) for r in read] == [4, 6]
                description, features, _ = localizer.observe(image)
                ids, dists = localizer.shortlist(description)
                refs, weights = localizer.references(ids)
                at_once, _ = localizer.verify(features, ids, dists, refs, weights=weights)
                assert sorted((c.place_id, c.inliers) for c in result.candidates) == sorted(
                    (c.place_id, c.inliers) for c in at_once
                )
                assert result.best.place_id == localizer.rank(at_once)[0].place_id
        finally:
            localizer.close()


def test_a_frame_verifying_every_candidate_matches_those_in_memory_first_and_ranks_as_at_once(
    street_map, street
):
    """With some of a frame's candidates in the cache, those are matched first while the others are
    read (their reads alone go to the map), and the ranking is the one of verifying the whole shortlist
    in retrieval order."""
    paths = sorted(street.query.glob("*.jpg"))[::3]
    settings = QuerySettings(mode="es+ps", top_c=10, min_verified=4)
    with MapStore.open(street_map, readonly=True) as store:
        localizer = Localizer(store, settings)
        read = record_keypoint_reads(store)
        matched: list[list[int]] = []
        matches = localizer.match

        def match(features, ids, refs, matcher=None):
            matched.append([int(i) for i in ids])
            return matches(features, ids, refs, matcher)

        localizer.match = match
        mixed = 0
        try:
            for path in paths:
                image = to_working(decode_image(path.read_bytes(), path.name))
                description, features, _ = localizer.observe(image)
                ids, dists = localizer.shortlist(description)
                in_memory = [int(i) for i in ids if int(i) in localizer.cache]
                read.clear()
                matched.clear()
                result = localizer.localize(image, plausible=lambda ids: np.ones(len(ids), bool))
                new = [int(i) for i in ids if int(i) not in in_memory]
                assert sorted(p for r in read for p in r) == sorted(new)  # only the others are read
                if in_memory:
                    assert matched[0] == in_memory  # matched first, in retrieval order
                mixed += bool(in_memory) and bool(new)
                refs, weights = localizer.references(ids)
                at_once, _ = localizer.verify(features, ids, dists, refs, weights=weights)
                ranked = localizer.rank(at_once)
                assert [(c.place_id, c.inliers, c.score) for c in result.candidates] == [
                    (c.place_id, c.inliers, c.score) for c in ranked
                ]
        finally:
            localizer.close()
    assert mixed >= 2  # frames with candidates both in memory and not


def test_a_stored_keypoint_count_that_is_no_count_leaves_the_chance_level_as_measured():
    for bad in (float("nan"), float("inf"), -5.0):
        record = {"level": 3.5, "spread": 0.2, "floor": 3.8, "pairs": 120, "keypoints": bad}
        calibration = scoring.Calibration.from_dict(record)
        assert scoring.chance_level(calibration, np.full(C, 500)) == 3.5
        assert np.all(
            np.isfinite(
                scoring.fused_score(np.arange(C), np.linspace(1, 2, C), calibration, n_ref=np.full(C, 500))
            )
        )


def test_the_steps_of_a_decisive_stop_cover_the_shortlist_once():
    assert list(scoring.verification_steps(20, 10, 2)) == [10, 12, 14, 16, 18, 20]
    assert list(scoring.verification_steps(11, 10, 2)) == [10, 11]
    assert list(scoring.verification_steps(5, 10, 2)) == [5]
    assert list(scoring.verification_steps(0, 10, 2)) == []


def test_a_few_inliers_over_few_kept_keypoints_stand_no_higher_than_the_verifiers_minimal_sample():
    """Places keeping 128 keypoints against the calibration's 2048: scaled alone, chance would be about
    one inlier, and 11 (a fundamental matrix's 7-point sample and a few) would be decisive and sure."""
    measured = scoring.Calibration(
        level=float(np.log1p(32)), spread=0.17, floor=float(np.log1p(42)), pairs=120, keypoints=2048.0
    )
    sampled = dataclasses.replace(measured, sample_inliers=7.0)
    kept = np.full(5, 128)
    inliers = np.array([11, 8, 7, 9, 8])
    assert scoring.chance_level(sampled, kept) == pytest.approx(np.log1p(7))
    assert scoring.chance_level(measured, kept) == pytest.approx(np.log1p(32) + np.log(128 / 2048))
    assert scoring.is_decisive(inliers, measured, kept, 8.0)
    assert not scoring.is_decisive(inliers, sampled, kept, 8.0)
    fused = scoring.fused_score(inliers, np.linspace(1.0, 1.4, 5), sampled, n_ref=kept)
    sure = scoring.answer_confidence(float(fused.max()), 11, measured, n_ref=kept)
    unsure = scoring.answer_confidence(float(fused.max()), 11, sampled, n_ref=kept)
    assert sure > 0.95 and unsure < 0.7
    # where the selection keeps most keypoints, the sample does not bind: the level scales as before
    many = np.full(5, 1500)
    assert scoring.chance_level(sampled, many) == scoring.chance_level(measured, many)


def test_each_verifier_names_its_minimal_sample_and_a_stored_calibration_gets_it(street_map):
    from vprdb.models import get_matcher
    from vprdb.pipeline.calibration import query_calibration

    assert get_matcher("mnn-ransac").sample_inliers == 7  # the fundamental matrix, the default
    assert get_matcher("mnn-ransac", estimator="ransac").sample_inliers == 4
    assert get_matcher("lighterglue", extractor="xfeat").sample_inliers == 0
    with MapStore.open(street_map, readonly=True) as store:
        view = store.utility_view()
        stored = query_calibration(store, get_matcher(store.settings.matcher), view)
        measured = query_calibration(store, get_matcher(store.settings.matcher, estimator="ransac"), view)
    assert stored.level == store.calibration()["level"] and stored.sample_inliers == 7
    assert measured.sample_inliers == 4
