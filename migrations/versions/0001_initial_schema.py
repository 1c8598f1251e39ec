"""Initial map schema: map metadata, traverses, places, per-cluster rows, keypoints by cluster.

Revision ID: 0001
Revises:
Create Date: 2026-12-12

Written by hand (autogenerate does not work on DuckDB). Integer ids come from sequences because
DuckDB has no SERIAL. Blobs read row by row are stored uncompressed on DuckDB (see vprdb/store/schema.py).
"""

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

UNCOMPRESSED = {"duckdb_compression": "uncompressed"}  # compiled by vprdb.store.schema on DuckDB only


def upgrade() -> None:
    traverse_seq = sa.Sequence("traverse_id_seq")
    place_seq = sa.Sequence("place_id_seq")
    op.execute(sa.schema.CreateSequence(traverse_seq))
    op.execute(sa.schema.CreateSequence(place_seq))
    op.create_table(
        "map_meta",
        sa.Column("id", sa.SmallInteger, primary_key=True, autoincrement=False),
        sa.Column("settings", sa.Text, nullable=False),
        sa.Column("model_versions", sa.Text, nullable=False),
        sa.Column("created_at", sa.DateTime, nullable=False),
        sa.Column("vocabulary", sa.LargeBinary),
        sa.Column("vocab_dim", sa.Integer),
        sa.Column("geo_lat", sa.Double),
        sa.Column("geo_lon", sa.Double),
        sa.Column("es_sum", sa.LargeBinary, nullable=False),
        sa.Column("es_places", sa.BigInteger, nullable=False),
    )
    op.create_table(
        "traverses",
        sa.Column("id", sa.BigInteger, primary_key=True, server_default=traverse_seq.next_value()),
        sa.Column("name", sa.Text, nullable=False, unique=True),
        sa.Column("conditions", sa.Text, nullable=False),
        sa.Column("created_at", sa.DateTime, nullable=False),
    )
    op.create_table(
        "places",
        sa.Column("id", sa.BigInteger, primary_key=True, server_default=place_seq.next_value()),
        sa.Column("traverse_id", sa.BigInteger, sa.ForeignKey("traverses.id"), nullable=False),
        sa.Column("seq_index", sa.BigInteger, nullable=False),
        sa.Column("image", sa.LargeBinary, nullable=False, info=UNCOMPRESSED),
        sa.Column("original_path", sa.Text, nullable=False),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("x", sa.Double),
        sa.Column("y", sa.Double),
        sa.Column("lat", sa.Double),
        sa.Column("lon", sa.Double),
        sa.Column("timestamp", sa.Double),
        sa.Column("vlad", sa.LargeBinary, nullable=False),
        sa.Column("assignment", sa.LargeBinary, nullable=False),
        sa.Column("assign_h", sa.Integer, nullable=False),
        sa.Column("assign_w", sa.Integer, nullable=False),
        sa.Column("neg_count", sa.BigInteger, nullable=False),
        sa.Column("num_keypoints", sa.Integer, nullable=False),
        sa.UniqueConstraint("traverse_id", "sha256", name="uq_places_traverse_sha256"),
    )
    op.create_table(
        "place_clusters",
        sa.Column("place_id", sa.BigInteger, sa.ForeignKey("places.id"), primary_key=True),
        sa.Column("cluster", sa.SmallInteger, primary_key=True, autoincrement=False),
        sa.Column("present", sa.Boolean, nullable=False),
        sa.Column("residual", sa.LargeBinary, nullable=False),
        sa.Column("ps_sum", sa.Double, nullable=False),
        sa.Column("num_keypoints", sa.Integer, nullable=False),
    )
    op.create_table(
        "keypoints",
        sa.Column("key", sa.BigInteger, primary_key=True, autoincrement=False),
        sa.Column("place_id", sa.BigInteger, sa.ForeignKey("places.id"), nullable=False),
        sa.Column("cluster", sa.SmallInteger, nullable=False),
        sa.Column("count", sa.Integer, nullable=False),
        sa.Column("dim", sa.Integer, nullable=False),
        sa.Column("xy", sa.LargeBinary, nullable=False, info=UNCOMPRESSED),
        sa.Column("descriptors", sa.LargeBinary, nullable=False, info=UNCOMPRESSED),
        sa.Column("scores", sa.LargeBinary, nullable=False, info=UNCOMPRESSED),
    )


def downgrade() -> None:
    for table in ("keypoints", "place_clusters", "places", "traverses", "map_meta"):
        op.drop_table(table)
    op.execute(sa.schema.DropSequence(sa.Sequence("place_id_seq")))
    op.execute(sa.schema.DropSequence(sa.Sequence("traverse_id_seq")))
