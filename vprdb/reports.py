"""What `info` and `utility` report, as plain dicts (the CLI only prints them)."""

from __future__ import annotations

import dataclasses

import numpy as np

from . import utility
from .store import MapStore
from .utility.estimator import batch_sampled


def map_info(target: str) -> dict:
    with MapStore.open(target, readonly=True) as store:
        view = store.utility_view()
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
        }


def utility_report(target: str, recompute: bool = False) -> dict:
    with MapStore.open(target, readonly=True) as store:
        view = store.utility_view()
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
                "ranking": [int(k) for k in view.ranking(i)],
            }
            for i, (pid, tid, seq) in enumerate(
                zip(view.place_ids, view.traverse_ids, view.seq_index, strict=True)
            )
        ],
    }
    if recompute and engine == "sampled":
        data.update(_sampled_check(settings, view, rows, es_sum, index, moments))
    elif recompute:
        slices = utility.distance_slices(rows.vlad, rows.residuals, settings.utility_distance)
        batch = utility.batch_utility(slices, rows.presence, rows.positions, settings.positive_radius)
        data["max_relative_difference"] = max(
            _relative_difference(batch.ps_sum, rows.ps_sum),
            _relative_difference(batch.es_sum, es_sum),
            _relative_difference(batch.neg_count.astype(float), rows.neg_count.astype(float)),
        )
    return data


def _sampled_check(settings, view, rows, es_sum, index, moments) -> dict:
    """A map under the estimator, against the estimator run afresh over the whole map.

    Its bookkeeping must agree exactly (the running sums, the negative pairs, the ES sums against the
    stored PS values): `max_relative_difference`. The stored PS values were estimated when each place
    came, against the map as it was then, so they drift from a fresh estimate: `drift` says by how much,
    in the terms a query sees (kept ES+PS cluster sets and ES bins).
    """
    slices = utility.distance_slices(rows.vlad, rows.residuals, settings.utility_distance)
    fresh = batch_sampled(
        index.place_ids,
        index.ranks,
        slices,
        rows.presence,
        rows.positions,
        settings.positive_radius,
        settings.utility_samples,
    )
    stored_ps = np.nan_to_num(utility.ps_values(utility.UtilityState(rows.ps_sum, rows.neg_count, es_sum)))
    values, pairs = moments
    stored_moments = np.zeros_like(fresh.moments.to_array()) if values is None else values
    bookkeeping = max(
        _relative_difference(fresh.moments.to_array(), stored_moments),
        _relative_difference(np.array([float(fresh.moments.negative_pairs)]), np.array([float(pairs)])),
        _relative_difference(stored_ps.sum(0), es_sum),
    )
    fresh_view = utility.UtilityView.build(
        view.place_ids, view.traverse_ids, view.seq_index, view.positions, view.presence, fresh.state
    )
    rows_all = np.arange(len(view))
    same = (view.kept(rows_all, "es+ps") == fresh_view.kept(rows_all, "es+ps")).all(1)
    fresh_ps = np.nan_to_num(utility.ps_values(fresh.state))
    return {
        "max_relative_difference": bookkeeping,
        "drift": {
            "kept_identical": float(same.mean()) if len(same) else 1.0,
            "es_bins_identical": bool((view.es_high == fresh_view.es_high).all()),
            "max_relative_ps": _relative_difference(fresh_ps, stored_ps),
        },
    }


def _relative_difference(a: np.ndarray, b: np.ndarray) -> float:
    if a.size == 0:
        return 0.0
    scale = max(float(np.abs(a).max()), 1e-12)
    return float(np.abs(a - b).max() / scale)
