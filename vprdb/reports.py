"""What `info` and `utility` report, as plain dicts (the CLI only prints them)."""

from __future__ import annotations

import dataclasses

import numpy as np

from . import utility
from .store import MapStore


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
        }


def utility_report(target: str, recompute: bool = False) -> dict:
    with MapStore.open(target, readonly=True) as store:
        view = store.utility_view()
        names = {t.id: t.name for t in store.traverses()}
        settings = store.settings
        if recompute:  # the descriptors only to recompute from them
            rows = store.utility_rows()
            es_sum, _ = store.es_state()
    data = {
        "map": target,
        "places": len(view),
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
    if recompute:
        slices = utility.distance_slices(rows.vlad, rows.residuals, settings.utility_distance)
        batch = utility.batch_utility(slices, rows.presence, rows.positions, settings.positive_radius)
        data["max_relative_difference"] = max(
            _relative_difference(batch.ps_sum, rows.ps_sum),
            _relative_difference(batch.es_sum, es_sum),
            _relative_difference(batch.neg_count.astype(float), rows.neg_count.astype(float)),
        )
    return data


def _relative_difference(a: np.ndarray, b: np.ndarray) -> float:
    if a.size == 0:
        return 0.0
    scale = max(float(np.abs(a).max()), 1e-12)
    return float(np.abs(a - b).max() / scale)
