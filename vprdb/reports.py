"""What `info` and `utility` report, as plain dicts (the CLI only prints them)."""

from __future__ import annotations

import dataclasses

import numpy as np

from . import scoring, utility
from .errors import MapDamagedError
from .store import EXACT_INDEX_BELOW, MapStore
from .utility.estimator import batch_sampled, replay_sampled, staleness_bound


def map_info(target: str) -> dict:
    with MapStore.open(target, readonly=True) as store, store.snapshot():  # counts that add up
        view = store.utility_view(fresh=False)  # ES and presence only: no PS value is read
        n = len(view)
        return {
            "map": target,
            "places": store.place_count(),
            "traverses": [
                {
                    "name": t.name,
                    "places": t.place_count,
                    "conditions": t.conditions,
                    "created_at": str(t.created_at),
                }
                for t in store.traverses()
            ],
            "settings": dataclasses.asdict(store.settings),
            "bytes": store.table_bytes(),
            "es": {
                "values": [round(float(v), 6) for v in view.es] if n else [],
                "low_clusters": [int(k) for k in np.flatnonzero(~view.es_high)] if n else [],
            },
            "clusters_per_place": float(view.presence.sum(1).mean()) if n else 0.0,
            "utility_estimator": store.utility_engine(),
            "global_index": global_index_info(store),
            "calibration": calibration_info(store),
        }


def global_index_info(store: MapStore) -> dict:
    """How a query of the map retrieves: an exact scan, or a compressed index stored or fitted."""
    fitted_at, coded, n = store.index_status()
    kind = "stored" if fitted_at is not None else "fitted at query start"
    if n < EXACT_INDEX_BELOW:
        kind = "exact"
    return {"kind": kind, "fitted_at": fitted_at, "coded": coded, "exact_below": EXACT_INDEX_BELOW}


def calibration_info(store: MapStore) -> dict:
    """The stored scoring calibration: "measured" (at how many places, by which verifier, what chance
    gives), "none" or "unreadable" (a query measures one in memory; the next ingest stores one)."""
    try:
        record = store.calibration()
    except MapDamagedError:  # not JSON
        return {"state": "unreadable"}
    if record is None:
        return {"state": "none"}
    calibration = scoring.Calibration.parse(record)
    if calibration is None:
        return {"state": "unreadable"}
    return {
        "state": "measured",
        "places": record.get("places"),
        "verifier": record.get("verifier"),
        "pairs": calibration.pairs,
        "floor_inliers": round(float(np.expm1(calibration.floor)), 1),
    }


def utility_report(target: str, recompute: bool = False) -> dict:
    # one snapshot: a place another writer commits meanwhile must not be in some of these reads only
    with MapStore.open(target, readonly=True) as store, store.snapshot():
        view = store.utility_view()
        rankings = view.rankings(np.arange(len(view)))  # a sampled map's estimated now, in blocks
        names = {t.id: t.name for t in store.traverses()}
        settings = store.settings
        engine = store.utility_engine()
        history = store.utility_history()
        if recompute:  # the descriptors only to recompute from them
            rows = store.utility_rows()
            es_sum, _ = store.es_state()
            index = store.place_index() if engine == "sampled" else None
            moments = store.moments()
    data = {
        "map": target,
        "places": len(view),
        "estimator": engine,
        "history": history,
        "clusters": [
            {
                "cluster": k,
                "es": float(view.es[k]),
                "bin": "high" if view.es_high[k] else "low",
                "places_present": int(view.presence[:, k].sum()),
            }
            for k in range(len(view.es))
        ],
        "rankings": [
            {
                "place_id": int(pid),
                "traverse": names.get(int(tid), "?"),
                "seq_index": int(seq),
                "ranking": [int(k) for k in ranking],
            }
            for pid, tid, seq, ranking in zip(
                view.place_ids, view.traverse_ids, view.seq_index, rankings, strict=True
            )
        ],
    }
    if recompute and engine == "sampled":
        data.update(_sampled_check(settings, view, rows, es_sum, index, moments, history))
    elif recompute:
        slices = utility.distance_slices(rows.vlad, rows.residuals, settings.utility_distance)
        batch = utility.batch_utility(slices, rows.presence, rows.positions, settings.positive_radius)
        data["max_relative_difference"] = max(
            _relative_difference(batch.ps_sum, rows.ps_sum),
            _relative_difference(batch.es_sum, es_sum),
            _relative_difference(batch.neg_count.astype(float), rows.neg_count.astype(float)),
        )
    return data


def _sampled_check(settings, view, rows, es_sum, index, moments, history) -> dict:
    """A map under the estimator against its replay (`replay_sampled`: the estimator run again over the
    places in commit order, from the size at which the map moved to it, with its refreshes):
    `max_relative_difference`.

    Each place's PS was estimated at some map size (`estimated_at`), at least the refresh bound;
    `drift` says how far the stored estimates (in `rows`; `view` gives the places' fields) lie from
    estimating every place afresh against today's map, in kept ES+PS cluster sets and ES bins. It is
    reported, not checked: readers of the map estimate the places they use afresh
    (`MapStore.utility_view`).
    """
    s = settings
    slices = utility.distance_slices(rows.vlad, rows.residuals, s.utility_distance)
    args = (rows.presence, rows.positions, s.positive_radius, s.utility_samples)
    switched_at, refresh_from = replay_points(history)
    replay = replay_sampled(index.ranks, slices, *args, switched_at, s.utility_refresh, refresh_from)
    values, pairs = moments
    stored_moments = np.zeros_like(replay.moments.to_array()) if values is None else values
    difference = max(
        _relative_difference(replay.state.ps_sum, rows.ps_sum),
        _relative_difference(replay.state.neg_count.astype(float), rows.neg_count.astype(float)),
        _relative_difference(replay.state.es_sum, es_sum),
        _relative_difference(replay.moments.to_array(), stored_moments),
        _relative_difference(np.array([float(replay.moments.negative_pairs)]), np.array([float(pairs)])),
        _relative_difference(replay.estimated_at.astype(float), index.estimated_at.astype(float)),
    )
    fresh = batch_sampled(index.place_ids, index.ranks, slices, *args)
    fields = view.place_ids, view.traverse_ids, view.seq_index, view.positions, view.presence
    fresh_view = utility.UtilityView.build(*fields, fresh.state)
    stored = utility.UtilityView.build(*fields, utility.UtilityState(rows.ps_sum, rows.neg_count, es_sum))
    every = np.arange(len(view))
    same = (stored.kept(every, "es+ps") == fresh_view.kept(every, "es+ps")).all(1)
    stored_ps = np.nan_to_num(stored.ps.astype(np.float64))
    n = len(view)
    return {
        "max_relative_difference": difference,
        "drift": {
            "kept_identical": float(same.mean()) if len(same) else 1.0,
            "es_bins_identical": bool((stored.es_high == fresh_view.es_high).all()),
            "max_relative_ps": _relative_difference(np.nan_to_num(utility.ps_values(fresh.state)), stored_ps),
            "oldest_estimate": int(index.estimated_at.min()) if n else 0,
            "refresh_bound": staleness_bound(n, s.utility_refresh),
        },
    }


def replay_points(history: list[dict]) -> tuple[int, int | None]:
    """(map size of the last re-estimate of every place, size at which an upgrade kept the estimates
    it found after that, or None) from a map's utility history."""
    switched_at, refresh_from = 0, None
    for h in history:
        if h.get("engine") != "sampled":
            continue
        if h.get("kept"):
            refresh_from = h["places"] if refresh_from is None else refresh_from
        else:
            switched_at, refresh_from = h["places"], None
    return switched_at, refresh_from


def _relative_difference(a: np.ndarray, b: np.ndarray) -> float:
    if a.size == 0:
        return 0.0
    scale = max(float(np.abs(a).max()), 1e-12)
    return float(np.abs(a - b).max() / scale)
