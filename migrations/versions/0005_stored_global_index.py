"""A large map's compressed global index, stored in the map: its model and a code per place.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15

New tables only, so an existing map upgrades in place (`vprdb db upgrade`) and reads as before: a map
without a stored index gets one at its next ingest once it is large enough, or from `vprdb index`.
"""

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "index_model",
        sa.Column("id", sa.SmallInteger, primary_key=True, autoincrement=False),
        sa.Column("conf", sa.Text, nullable=False),
        sa.Column("fitted_places", sa.BigInteger, nullable=False),
        sa.Column("created_at", sa.DateTime, nullable=False),
        sa.Column("mean", sa.LargeBinary, nullable=False),
        sa.Column("components", sa.LargeBinary, nullable=False),
        sa.Column("centroids", sa.LargeBinary, nullable=False),
    )
    op.create_table(
        "place_codes",
        sa.Column("place_id", sa.BigInteger, primary_key=True, autoincrement=False),
        sa.Column("list", sa.Integer, nullable=False),
        sa.Column("code", sa.LargeBinary, nullable=False),
    )


def downgrade() -> None:
    op.drop_table("place_codes")
    op.drop_table("index_model")
