"""Soft selection: inliers weighed by their cluster's PS utility, beside the hard cuts."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import run_cli

from vprdb import scoring
from vprdb.config import QuerySettings
from vprdb.errors import VprdbError
from vprdb.images import decode_image, to_working
from vprdb.pipeline import Localizer
from vprdb.store import MapStore
from vprdb.types import MatchResult
from vprdb.utility import cluster_weights, keypoint_weights, weighted_inliers


def match_on(reference: np.ndarray) -> MatchResult:
    """Inlier matches onto the given reference keypoints (query side numbered in order)."""
    reference = np.asarray(reference, np.int64)
    return MatchResult(np.stack([np.arange(reference.size), reference], 1), np.ones(reference.size, bool))


def test_a_place_whose_clusters_are_equally_useful_counts_each_inlier_once():
    clusters = np.array([0, 0, 1, 2, 2, 2, 3])
    for ps in (np.full(4, 0.7), np.full(4, np.nan)):  # equal utility; no negatives yet
        weights = keypoint_weights(cluster_weights(ps, 4.0), clusters)
        np.testing.assert_array_equal(weights, np.ones(7))
        assert weighted_inliers(match_on([0, 3, 6]), weights) == 3.0
    unequal = keypoint_weights(cluster_weights(np.array([0.1, 0.5, 0.9, 0.3]), 2.0), clusters)
    assert unequal.mean() == pytest.approx(1.0)  # the scale of an inlier count is kept
    assert unequal[4] > unequal[2] > unequal[0]
    assert keypoint_weights(cluster_weights(np.zeros(4), 1.0), clusters).tolist() == [1.0] * 7
    with pytest.raises(VprdbError, match="power"):
        cluster_weights(np.ones(4), -1.0)
    with pytest.raises(VprdbError, match="soft_power"):
        QuerySettings(mode="ps-soft", soft_power=float("nan"))


def test_inliers_on_repeated_texture_are_down_weighted_and_the_right_place_wins():
    # Every candidate: 100 keypoints on a texture every place shares (cluster 0, low PS utility) and
    # 100 on what tells it apart (clusters 1..3). The globally nearest place is wrong and verifies
    # mostly on the texture; the right place (second by retrieval) on its distinctive clusters.
    clusters = np.repeat([0, 1, 2, 3], [100, 34, 33, 33])
    ps = np.array([0.2, 0.6, 0.6, 0.6])
    weights = keypoint_weights(cluster_weights(ps, 1.0), clusters)
    texture, distinct = np.arange(100), np.arange(100, 200)
    matches = [match_on(texture[:60]), match_on(distinct[:40])] + [match_on(distinct[:k]) for k in (5, 8, 6)]
    distances = np.array([1.00, 1.02, 1.10, 1.12, 1.15])
    calibration = scoring.calibrate(np.array([4, 6, 5, 7, 5, 6, 8, 4]))
    counts = np.array([m.num_inliers for m in matches])
    weighted = np.array([weighted_inliers(m, weights) for m in matches])
    assert weighted[0] == pytest.approx(30.0) and weighted[1] == pytest.approx(60.0)
    hard = scoring.rank_order(scoring.fused_score(counts, distances, calibration))
    soft = scoring.rank_order(scoring.fused_score(weighted, distances, calibration))
    assert hard[0] == 0  # counted alike, the texture's inliers win
    assert soft[0] == 1


@pytest.fixture(scope="module")
def store(small_map):
    with MapStore.open(small_map, readonly=True) as s:
        yield s


def localize_all(store, small_map, settings: QuerySettings):
    localizer = Localizer(store, settings)
    try:
        out = []
        for i in (2, 5, 9):
            path = small_map.parent / "query" / f"frame_{i:04d}.jpg"
            out.append(localizer.localize(to_working(decode_image(path.read_bytes(), path.name))))
        return out
    finally:
        localizer.close()


def test_a_soft_mode_reads_its_cuts_keypoints_and_weighs_all_alike_at_power_0(store, small_map):
    vanilla = localize_all(store, small_map, QuerySettings(mode="vanilla", top_c=5))
    flat = localize_all(store, small_map, QuerySettings(mode="ps-soft", top_c=5, soft_power=0.0))
    weighed = localize_all(store, small_map, QuerySettings(mode="ps-soft", top_c=5, soft_power=4.0))
    for v, f, w in zip(vanilla, flat, weighed, strict=True):
        key = [(c.place_id, c.inliers, c.kept_keypoints, c.score, c.paper_score) for c in v.candidates]
        assert [
            (c.place_id, c.inliers, c.kept_keypoints, c.score, c.paper_score) for c in f.candidates
        ] == key
        assert v.confidence == f.confidence
        by_place = {c.place_id: c for c in v.candidates}
        for c in w.candidates:  # the same matches, counted by utility
            assert (c.inliers, c.kept_keypoints) == (
                by_place[c.place_id].inliers,
                by_place[c.place_id].kept_keypoints,
            )
    assert any(c.evidence != c.inliers for w in weighed for c in w.candidates)
    es = localize_all(store, small_map, QuerySettings(mode="es", top_c=5))
    es_soft = localize_all(store, small_map, QuerySettings(mode="es+ps-soft", top_c=5))
    for e, s in zip(es, es_soft, strict=True):
        kept = {c.place_id: (c.inliers, c.kept_keypoints) for c in e.candidates}
        assert {c.place_id: (c.inliers, c.kept_keypoints) for c in s.candidates} == kept


def test_query_and_eval_offer_the_soft_modes_beside_the_hard_ones(street_map, street):
    frame = sorted(street.query.iterdir())[3]
    line = json.loads(run_cli("query", str(street_map), str(frame), "--mode", "es+ps-soft").stdout)
    assert line["place"]["id"] >= 1 and 0 <= line["confidence"] <= 1
    bad = run_cli(
        "query", str(street_map), str(frame), "--mode", "ps-soft", "--soft-power", "-1", check=False
    )
    assert bad.returncode == 1 and "soft_power" in bad.stderr and "Traceback" not in bad.stderr
    proc = run_cli(
        "eval",
        str(street_map),
        str(street.query),
        "--gt",
        str(street.ground_truth),
        "--modes",
        "vanilla,es,ps-soft,es+ps-soft",
        "--soft-power",
        "0",
        "--top-c",
        "5",
        "--sequence",
        "--json",
    )
    rows = {(r["mode"], r["sequence"]): r for r in json.loads(proc.stdout)["rows"]}
    for soft, hard in (("ps-soft", "vanilla"), ("es+ps-soft", "es")):
        for seq in (False, True):  # all weights 1: the hard cut's answers, storage and matching
            a, b = rows[(soft, seq)], rows[(hard, seq)]
            assert {k: a[k] for k in a if k != "mode"} == {k: b[k] for k in b if k != "mode"}
    assert rows[("ps-soft", False)]["storage"] == 1.0
    assert "es+ps-soft +seq" in proc.stderr
