"""What `info`, `utility` and `query` report, as plain dicts (the CLI only prints them)."""

from __future__ import annotations

import dataclasses

import numpy as np

from . import utility
from .pipeline import Localizer, QueryResult
from .sources import Frame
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


def result_json(localizer: Localizer, frame: Frame, result: QueryResult, with_top: bool) -> dict:
    """One query's JSON line: the frame, the best place, its score, and per-stage timings."""
    meta = localizer.place_meta
    best = result.best
    out = {
        "frame": frame.name,
        "place": meta(best.place_id),
        "score": round(best.score, 5),
        "inliers": best.inliers,
        "query_keypoints": result.query_keypoints,
        "timings_ms": {k: round(v, 2) for k, v in result.timings_ms.items()},
    }
    if with_top:
        out["top"] = [
            {
                "place_id": c.place_id,
                "score": round(c.score, 5),
                "inliers": c.inliers,
                "kept_keypoints": c.kept_keypoints,
                "global_distance": round(c.global_distance, 5),
            }
            for c in result.candidates
        ]
    return out
