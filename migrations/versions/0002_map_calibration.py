"""The map's calibration of its scoring: a JSON record measured on the map's own places.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-15

One nullable column, so an existing map upgrades in place (`vprdb db upgrade`) and gets its calibration
at its next ingest or `vprdb calibrate`; until then queries measure it in memory.
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("map_meta", sa.Column("calibration", sa.Text))


def downgrade() -> None:
    op.drop_column("map_meta", "calibration")
