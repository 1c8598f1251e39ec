"""The utility estimator of a map: which engine its sums follow, the sampled estimator's state.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16

Nullable columns, so an existing map upgrades in place (`vprdb db upgrade`). Existing maps stay on the
exact engine and never move by themselves: their settings get `utility_estimator = "exact"` and
`utility_switch_at = null` (`vprdb utility MAP --estimator sampled` moves one). Every place gets its
reservoir rank, a seeded hash of its sha256, so that the map can move to the estimator later.
"""

import hashlib
import json

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

NEW_SETTINGS = {"utility_estimator": "exact", "utility_switch_at": None, "utility_samples": 1024}


def _rank(sha256: str, seed: int) -> int:
    """As vprdb.utility.estimator.content_rank computes it (a copy: a revision must not change)."""
    digest = hashlib.blake2b(f"{seed}:{sha256}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little", signed=True)


def upgrade() -> None:
    op.add_column("map_meta", sa.Column("utility_engine", sa.Text))
    op.add_column("map_meta", sa.Column("utility_history", sa.Text))
    op.add_column("map_meta", sa.Column("utility_moments", sa.LargeBinary))
    op.add_column("map_meta", sa.Column("negative_pairs", sa.BigInteger))
    op.create_table(
        "place_ranks",
        sa.Column("place_id", sa.BigInteger, primary_key=True, autoincrement=False),
        sa.Column("rank", sa.BigInteger, nullable=False),
    )
    conn = op.get_bind()
    row = conn.execute(sa.text("SELECT settings FROM map_meta WHERE id = 1")).one_or_none()
    if row is None:  # a map being created: its record is written after the schema
        return
    settings = {**NEW_SETTINGS, **json.loads(row[0])}
    conn.execute(
        sa.text("UPDATE map_meta SET settings = :s, utility_engine = 'exact' WHERE id = 1"),
        {"s": json.dumps(settings, sort_keys=True)},
    )
    seed = int(settings.get("seed", 0))
    places = conn.execute(sa.text("SELECT id, sha256 FROM places")).all()
    if places:
        conn.execute(
            sa.text("INSERT INTO place_ranks (place_id, rank) VALUES (:i, :r)"),
            [{"r": _rank(sha, seed), "i": int(pid)} for pid, sha in places],
        )


def downgrade() -> None:
    conn = op.get_bind()
    row = conn.execute(sa.text("SELECT settings, utility_engine FROM map_meta WHERE id = 1")).one_or_none()
    if row is not None:
        if row[1] == "sampled":
            raise RuntimeError(
                "this map's utility follows the sampled estimator, which revision 0002 cannot read: "
                "run `vprdb utility MAP --estimator exact` first"
            )
        settings = {k: v for k, v in json.loads(row[0]).items() if k not in NEW_SETTINGS}
        conn.execute(
            sa.text("UPDATE map_meta SET settings = :s WHERE id = 1"),
            {"s": json.dumps(settings, sort_keys=True)},
        )
    op.drop_table("place_ranks")
    for column in ("negative_pairs", "utility_moments", "utility_history", "utility_engine"):
        op.drop_column("map_meta", column)
