"""What the concurrency and fault tests (and their benchmarks) demand of a map after the fact.

`map_problems` reads a map behind the store's back and lists what is not whole (`edit_duckdb` edits one
there); `recompute_gap` is the
largest relative difference between the stored utility sums and a batch recompute of the places present.
"""

from __future__ import annotations

import duckdb
import numpy as np
import sqlalchemy as sa
from sqlalchemy.pool import NullPool

from vprdb.config import map_settings
from vprdb.reports import utility_report
from vprdb.store import MapStore
from vprdb.store.engine import resolve
from vprdb.synthetic import Street, StreetConfig, TraverseStyle, write_traverse

SMALL = map_settings(max_keypoints=128, width=320, height=240, position_kind="frames")
WHOLE_PLACE_CHECKS = {
    "places without K cluster rows": """
        SELECT count(*) FROM places p
        WHERE (SELECT count(*) FROM place_clusters c WHERE c.place_id = p.id) <> {k}""",
    "places whose keypoint rows do not add up": """
        SELECT count(*) FROM places p
        WHERE p.num_keypoints <> (SELECT coalesce(sum(count), 0) FROM keypoints q WHERE q.place_id = p.id)""",
    "cluster rows whose keypoint count has no keypoint row": """
        SELECT count(*) FROM place_clusters c
        WHERE c.num_keypoints > 0 AND NOT EXISTS (
            SELECT 1 FROM keypoints q WHERE q.place_id = c.place_id AND q.cluster = c.cluster)""",
    "places with an empty image": "SELECT count(*) FROM places WHERE octet_length(image) = 0",
}


def map_problems(target: str) -> list[str]:
    """Empty when the map opens and holds only whole places whose ES sums cover exactly them."""
    with MapStore.open(target, readonly=True) as store:
        k = store.settings.num_clusters
        n = store.place_count()
        _, es_places = store.es_state()
    problems = [] if es_places == n else [f"ES sums cover {es_places} places, the map holds {n}"]
    engine = sa.create_engine(resolve(target)[1], poolclass=NullPool)
    try:
        with engine.connect() as conn:
            for what, query in WHOLE_PLACE_CHECKS.items():
                bad = conn.execute(sa.text(query.format(k=k))).scalar_one()
                if bad:
                    problems.append(f"{bad} {what}")
    finally:
        engine.dispose()
    return problems


def recompute_gap(target: str) -> float:
    return float(utility_report(target, recompute=True)["max_relative_difference"])


def traverse_counts(target: str) -> dict[str, int]:
    with MapStore.open(target, readonly=True) as store:
        return {t.name: t.place_count for t in store.traverses()}


def place_traverse_order(target: str) -> np.ndarray:
    """Traverse id of each place, in id (commit) order."""
    with MapStore.open(target, readonly=True) as store:
        return store.utility_rows().traverse_ids


def write_traverses(folder, names: list[str], frames: int = 8, seed: int = 21) -> dict[str, str]:
    """Small traverses of one synthetic street, each seen by another team (camera offset, light)."""
    street = Street(StreetConfig(seed=seed, num_frames=frames, width=SMALL.width, height=SMALL.height))
    out = {}
    for i, name in enumerate(names):
        style = TraverseStyle(lateral_shift_m=0.3 * i, brightness=1.0 - 0.07 * i, noise=2.0 * i, seed=i)
        out[name] = str(write_traverse(street, style, folder, name))
    return out


def create_small_map(target: str) -> str:
    """An empty map that is quick to fill: 320x240 working images, 128 keypoints, frame positions."""
    MapStore.create(target, SMALL).close()
    return target


def edit_duckdb(path, statement: str) -> None:
    """Run one statement on a DuckDB map's file behind vprdb's back (damage it, as a hand edit would)."""
    conn = duckdb.connect(str(path))
    try:
        conn.execute(statement)
    finally:
        conn.close()
