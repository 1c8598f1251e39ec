"""The sampled estimator's refresh: the map size each place's estimate was made at; ES as pair sums.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-17

A nullable column, so an existing map upgrades in place (`vprdb db upgrade`); every map gets the
setting `utility_refresh = 2`. An exact map changes nothing else. A map under the sampled estimator
keeps its estimates: each place's estimate was made when it came (or when the map last moved to the
estimator), which is what the column records; its ES sum, stored as the sum of the places' PS values,
becomes the sum over negative pairs the estimator now keeps (scaled by the map's negative pairs per
place, as readers scaled it, so every ES value stays what it was); and its history records that the
estimates were kept at this size, so that `vprdb utility MAP --check` replays them as they were made.
From then on its ingest refreshes the stalest places.
"""

import json
from datetime import UTC, datetime

import numpy as np
import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None

REFRESH = 2


def _meta(conn) -> sa.Row | None:
    return conn.execute(
        sa.text(
            "SELECT settings, utility_engine, utility_history, es_sum, es_places, negative_pairs "
            "FROM map_meta WHERE id = 1"
        )
    ).one_or_none()


def _scaled(blob: bytes, factor: float) -> bytes:
    return (np.frombuffer(blob, "<f8") * factor).astype("<f8").tobytes()


def upgrade() -> None:
    op.add_column("place_ranks", sa.Column("estimated_at", sa.BigInteger))
    conn = op.get_bind()
    row = _meta(conn)
    if row is None:  # a map being created: its record is written after the schema
        return
    settings_text, engine, history_text, es_blob, es_places, pairs = row
    settings = {"utility_refresh": REFRESH, **json.loads(settings_text)}
    conn.execute(
        sa.text("UPDATE map_meta SET settings = :s WHERE id = 1"), {"s": json.dumps(settings, sort_keys=True)}
    )
    if engine != "sampled":
        return
    history = json.loads(history_text or "[]")
    switched_at = next((h["places"] for h in reversed(history) if h.get("engine") == "sampled"), 0)
    conn.execute(  # the batch at the switch, then each place against the places before it
        sa.text(
            "UPDATE place_ranks SET estimated_at = GREATEST(:s, o.row) FROM "
            "(SELECT id, row_number() OVER (ORDER BY id) AS row FROM places) AS o "
            "WHERE place_ranks.place_id = o.id"
        ),
        {"s": int(switched_at)},
    )
    n = int(es_places)
    factor = int(pairs or 0) / n if n else 0.0
    history.append(
        {
            "engine": "sampled",
            "from": "sampled",
            "places": n,
            "kept": True,
            "reason": "schema upgrade: estimates kept, refreshed from here",
            "samples": settings.get("utility_samples"),
            "refresh": REFRESH,
            "at": datetime.now(UTC).replace(tzinfo=None).isoformat(),
        }
    )
    conn.execute(
        sa.text("UPDATE map_meta SET es_sum = :e, utility_history = :h WHERE id = 1"),
        {"e": _scaled(es_blob, factor), "h": json.dumps(history, sort_keys=True)},
    )


def downgrade() -> None:
    conn = op.get_bind()
    row = _meta(conn)
    if row is not None:
        settings_text, engine, _, es_blob, es_places, pairs = row
        settings = {k: v for k, v in json.loads(settings_text).items() if k != "utility_refresh"}
        values = {"s": json.dumps(settings, sort_keys=True), "e": es_blob}
        if engine == "sampled" and pairs:  # back to the sum of PS values that revision 0003 scales
            values["e"] = _scaled(es_blob, int(es_places) / int(pairs))
        conn.execute(sa.text("UPDATE map_meta SET settings = :s, es_sum = :e WHERE id = 1"), values)
    op.drop_column("place_ranks", "estimated_at")
