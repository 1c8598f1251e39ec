"""The map's own evidence for the fused score: how well its wrong place pairs verify by chance.

Wrong pairs are random places far apart (beyond `FAR_RADII` positive radii, or beyond 2P on a map too
small for that): on a densely sampled traverse the places just beyond 2P still share much of their view
and verify like the same place. Each pair is matched over all stored keypoints with the map's matcher.
The sample is seeded, so the same map always gives the same calibration.

Chance consensus depends on the verifier (a fundamental matrix collects more random matches than a
homography), so a stored calibration names the verifier it was measured with, and a query whose verifier
differs measures its own.
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from threadpoolctl import threadpool_limits

from .. import scoring
from ..errors import MapDamagedError
from ..models import Matcher
from ..store import MapStore
from ..utility import UtilityView
from .components import build_matcher

FAR_RADII = 10.0
ANCHORS = 40
PAIRS_PER_ANCHOR = 3
RECALIBRATE_GROWTH = 0.1


def wrong_pairs(
    positions: np.ndarray, radius: float, rng: np.random.Generator, anchors: int, per_anchor: int
) -> list[tuple[int, int]]:
    """(row, row) pairs: anchors spread evenly over the map, each with random places far from it."""
    n = len(positions)
    pairs: list[tuple[int, int]] = []
    for a in np.unique(np.linspace(0, n - 1, min(anchors, n)).round().astype(int)):
        gap = np.linalg.norm(positions - positions[a], axis=1)
        far = np.flatnonzero(gap > FAR_RADII * radius)
        if far.size == 0:
            far = np.flatnonzero(gap > 2 * radius)
        for b in rng.choice(far, size=min(per_anchor, far.size), replace=False):
            pairs.append((int(a), int(b)))
    return pairs


def verifier_name(matcher: Matcher) -> str:
    """What verified a calibration's pairs: the matcher, with mnn-ransac's geometric estimator."""
    estimator = getattr(matcher, "conf", {}).get("estimator")
    return f"{matcher.name}:{estimator}" if estimator else matcher.name


def stored_verifier(record: dict, map_matcher: str) -> str:
    """The verifier of a stored calibration; one stored before they were named used the paper's RANSAC."""
    legacy = f"{map_matcher}:ransac" if map_matcher == "mnn-ransac" else map_matcher
    return str(record.get("verifier", legacy))


def measure_calibration(
    store: MapStore,
    matcher: Matcher,
    *,
    anchors: int = ANCHORS,
    per_anchor: int = PAIRS_PER_ANCHOR,
    threads: int = 2,
    view: UtilityView | None = None,
) -> scoring.Calibration:
    """Verify a seeded sample of the map's wrong pairs; `NEUTRAL` when the map has none.

    `view`: the map's utility view when the caller holds one already; otherwise only the places' ids
    and positions are read (the utility's cluster rows are 16 a place).
    """
    ids, positions = (view.place_ids, view.positions) if view is not None else _places(store)
    settings = store.settings
    rng = np.random.default_rng(settings.seed)
    pairs = wrong_pairs(positions, settings.positive_radius, rng, anchors, per_anchor)
    if not pairs:
        return scoring.NEUTRAL
    needed = sorted({int(ids[r]) for pair in pairs for r in pair})
    features = {pid: feats for pid, (feats, _) in store.keypoints(needed).items()}
    size = (settings.width, settings.height)

    def inliers(pair: tuple[int, int]) -> int:
        a, b = (features[int(ids[r])] for r in pair)
        return matcher.match(a, b, size).num_inliers

    with threadpool_limits(1, user_api="blas"), ThreadPoolExecutor(max(1, threads)) as pool:
        counts = np.array(list(pool.map(inliers, pairs)))
    offered = np.array([len(features[int(ids[b])]) for _, b in pairs])
    return dataclasses.replace(scoring.calibrate(counts, offered), sample_inliers=sample_inliers(matcher))


def _places(store: MapStore) -> tuple[np.ndarray, np.ndarray]:
    """(ids (N,), positions (N, 2)) of every place, in id order."""
    index = store.place_index()
    return index.place_ids, index.positions


def sample_inliers(matcher: Matcher) -> int:
    """The inliers the matcher's verifier gives any pair it fits a model to (0 when unknown)."""
    return int(getattr(matcher, "sample_inliers", 0))


def calibrate_map(store: MapStore, matcher: Matcher | None = None) -> scoring.Calibration:
    """Measure the map's calibration with its own matcher and store it, with the map's size then."""
    matcher = matcher or build_matcher(store.settings.matcher, store.settings)
    calibration = measure_calibration(store, matcher)
    record = {**calibration.as_dict(), "verifier": verifier_name(matcher), "places": store.place_count()}
    with store.writer() as w:
        w.set_calibration(record)
    return calibration


def refresh_calibration(store: MapStore, growth: float = RECALIBRATE_GROWTH) -> scoring.Calibration | None:
    """Measure and store the map's calibration again if it is due after the map grew; None if the stored
    one stands.

    The wrong pairs are a fixed-size sample of a statistic of the whole map, so a few new places among
    many do not move it, while measuring costs the same verifications and scattered keypoint reads at
    any size (1.5 s at a million places). Due when none is stored or it does not read, another verifier
    measured it, its map was too small for the full sample, its size was not recorded, or the map has
    grown by more than `growth` of that size since.
    """
    matcher = build_matcher(store.settings.matcher, store.settings)
    stored = stored_record(store)[0] or {}
    pairs, measured_at = (stored.get(key) for key in ("pairs", "places"))
    stands = (
        bool(stored)
        and stored_verifier(stored, store.settings.matcher) == verifier_name(matcher)
        and isinstance(pairs, int)
        and pairs >= ANCHORS * PAIRS_PER_ANCHOR
        and isinstance(measured_at, int)
        and 0 < store.place_count() <= measured_at * (1.0 + growth)
    )
    return None if stands else calibrate_map(store, matcher)


def stored_record(store: MapStore) -> tuple[dict | None, bool]:
    """(the map's stored calibration record if it reads as one, whether a record is stored at all).

    The calibration is measured from the map alone, so a record that does not read (edited by hand,
    damaged) is measured again rather than refused: by the next ingest, in memory by a query.
    """
    try:
        record = store.calibration()
    except MapDamagedError:  # not JSON
        return None, True
    if record is None:
        return None, False
    return (record if scoring.Calibration.parse(record) else None), True


def query_calibration(store: MapStore, matcher: Matcher, view: UtilityView) -> scoring.Calibration:
    """The calibration a query verifying with `matcher` ranks by: the stored one if that verifier
    measured it, one measured now if another did (in memory: a query opens the map read-only), and
    `NEUTRAL` for a map never calibrated (`vprdb calibrate` measures one)."""
    stored, present = stored_record(store)
    if not present:
        return scoring.NEUTRAL
    if stored and stored_verifier(stored, store.settings.matcher) == verifier_name(matcher):
        calibration = scoring.Calibration.from_dict(stored)  # one stored before it recorded the sample
        return dataclasses.replace(calibration, sample_inliers=sample_inliers(matcher))
    return measure_calibration(store, matcher, view=view)
