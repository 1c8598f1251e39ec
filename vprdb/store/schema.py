"""The map's tables (SQLAlchemy Core), shared by every backend.

Arrays are stored as raw little-endian numpy bytes (see `blobs.py`); ids come from sequences because
DuckDB has no SERIAL. Blobs that are read a few rows at a time carry `UNCOMPRESSED`: DuckDB would
otherwise pick ZSTD for them, and reading one row of a ZSTD segment decompresses the whole segment
(100+ ms for one keypoint row of a 200-place map, against 0.5 ms uncompressed).

The Alembic migrations in `migrations/versions/` create exactly these tables (a test compares them);
this module is what queries are written against, never what builds a map.
"""

from __future__ import annotations

from datetime import UTC, datetime

import sqlalchemy as sa
from sqlalchemy.ext.compiler import compiles
from sqlalchemy.schema import CreateColumn

metadata = sa.MetaData()

UNCOMPRESSED = {"duckdb_compression": "uncompressed"}  # Column(info=...) for blobs read row by row
KEY_STRIDE = 256  # keypoints.key = place_id * KEY_STRIDE + cluster (K <= 128)


@compiles(CreateColumn, "duckdb")
def _duckdb_column(element: CreateColumn, compiler, **kw) -> str:
    text = compiler.visit_create_column(element, **kw)
    method = element.element.info.get("duckdb_compression")
    return f"{text} USING COMPRESSION {method}" if text and method else text


traverse_id_seq = sa.Sequence("traverse_id_seq", metadata=metadata)
place_id_seq = sa.Sequence("place_id_seq", metadata=metadata)

# One row (id = 1): what the map was built with, its vocabulary and its map-level utility sums.
map_meta = sa.Table(
    "map_meta",
    metadata,
    sa.Column("id", sa.SmallInteger, primary_key=True, autoincrement=False),
    sa.Column("settings", sa.Text, nullable=False),  # MapSettings.to_json()
    sa.Column("model_versions", sa.Text, nullable=False),  # JSON object: vprdb and model versions
    sa.Column("created_at", sa.DateTime, nullable=False),  # UTC
    sa.Column("vocabulary", sa.LargeBinary),  # (K, D) float32 centroids, set on the first traverse
    sa.Column("vocab_dim", sa.Integer),  # D of the vocabulary
    sa.Column("geo_lat", sa.Double),  # origin of the local metric frame of a GPS map
    sa.Column("geo_lon", sa.Double),
    sa.Column("es_sum", sa.LargeBinary, nullable=False),  # (K,) float64
    sa.Column("es_places", sa.BigInteger, nullable=False),  # places the ES sums cover
    sa.Column("calibration", sa.Text),  # JSON: the scoring's calibration on the map's own places
    sa.Column("utility_engine", sa.Text),  # "exact" or "sampled": what the stored sums mean now
    sa.Column("utility_history", sa.Text),  # JSON list: each change of engine (places, time, reason)
    sa.Column("utility_moments", sa.LargeBinary),  # sampled: (K*D + K,) float64 running sums
    sa.Column("negative_pairs", sa.BigInteger),  # sampled: ordered (place, negative) pairs, exact
)

traverses = sa.Table(
    "traverses",
    metadata,
    sa.Column(
        "id", sa.BigInteger, traverse_id_seq, primary_key=True, server_default=traverse_id_seq.next_value()
    ),
    sa.Column("name", sa.Text, nullable=False, unique=True),
    sa.Column("conditions", sa.Text, nullable=False),
    sa.Column("created_at", sa.DateTime, nullable=False),  # UTC
)

places = sa.Table(
    "places",
    metadata,
    sa.Column("id", sa.BigInteger, place_id_seq, primary_key=True, server_default=place_id_seq.next_value()),
    sa.Column("traverse_id", sa.BigInteger, sa.ForeignKey("traverses.id"), nullable=False),
    sa.Column("seq_index", sa.BigInteger, nullable=False),
    sa.Column("image", sa.LargeBinary, nullable=False, info=UNCOMPRESSED),  # JPEG at working resolution
    sa.Column("original_path", sa.Text, nullable=False),
    sa.Column("sha256", sa.String(64), nullable=False),
    sa.Column("x", sa.Double),
    sa.Column("y", sa.Double),
    sa.Column("lat", sa.Double),
    sa.Column("lon", sa.Double),
    sa.Column("timestamp", sa.Double),  # seconds, as the source gave them
    sa.Column("vlad", sa.LargeBinary, nullable=False),  # (K*D,) float32
    sa.Column("assignment", sa.LargeBinary, nullable=False),  # (h, w) int16 cluster map
    sa.Column("assign_h", sa.Integer, nullable=False),
    sa.Column("assign_w", sa.Integer, nullable=False),
    sa.Column("neg_count", sa.BigInteger, nullable=False),
    sa.Column("num_keypoints", sa.Integer, nullable=False),
    sa.UniqueConstraint("traverse_id", "sha256", name="uq_places_traverse_sha256"),
)

place_clusters = sa.Table(
    "place_clusters",
    metadata,
    sa.Column("place_id", sa.BigInteger, sa.ForeignKey("places.id"), primary_key=True),
    sa.Column("cluster", sa.SmallInteger, primary_key=True, autoincrement=False),
    sa.Column("present", sa.Boolean, nullable=False),
    sa.Column("residual", sa.LargeBinary, nullable=False),  # (D,) float32 raw residual sum V_K
    sa.Column("ps_sum", sa.Double, nullable=False),
    sa.Column("num_keypoints", sa.Integer, nullable=False),
)

# The sampled estimator's per-place state: the reservoir order (a seeded hash of the sha256) and the map
# size the stored estimate was made at (NULL under the exact engine). A table of its own: DuckDB cannot
# drop a column of a table others reference, so a downgrade drops it.
place_ranks = sa.Table(
    "place_ranks",
    metadata,
    sa.Column("place_id", sa.BigInteger, primary_key=True, autoincrement=False),
    sa.Column("rank", sa.BigInteger, nullable=False),
    sa.Column("estimated_at", sa.BigInteger),
)

# Only clusters that own keypoints get a row; a query reads the rows of the clusters it keeps, by
# `key`: a single-column key, because DuckDB answers `key IN (...)` from its index but scans the whole
# table (blobs included) for a composite `(place_id, cluster) IN (...)`.
keypoints = sa.Table(
    "keypoints",
    metadata,
    sa.Column("key", sa.BigInteger, primary_key=True, autoincrement=False),  # place_id * KEY_STRIDE + cluster
    sa.Column("place_id", sa.BigInteger, sa.ForeignKey("places.id"), nullable=False),
    sa.Column("cluster", sa.SmallInteger, nullable=False),
    sa.Column("count", sa.Integer, nullable=False),
    sa.Column("dim", sa.Integer, nullable=False),
    sa.Column("xy", sa.LargeBinary, nullable=False, info=UNCOMPRESSED),  # (n, 2) float32 pixels
    sa.Column("descriptors", sa.LargeBinary, nullable=False, info=UNCOMPRESSED),  # (n, dim) float16
    sa.Column("scores", sa.LargeBinary, nullable=False, info=UNCOMPRESSED),  # (n,) float16
)

# A large map's compressed global index (`compressed_index.py`), kept in the map so that a query reads
# each place's reduced vector instead of fitting the index and projecting every VLAD at its start. One
# model row (id = 1): the projection and coarse lists, fitted once on a sample of the map; then a code
# row a place, written with the place. Tables of their own, so a downgrade drops them.
index_model = sa.Table(
    "index_model",
    metadata,
    sa.Column("id", sa.SmallInteger, primary_key=True, autoincrement=False),
    sa.Column("conf", sa.Text, nullable=False),  # JSON: the index's settings
    sa.Column("fitted_places", sa.BigInteger, nullable=False),  # the map's size when it was fitted
    sa.Column("created_at", sa.DateTime, nullable=False),  # UTC
    sa.Column("mean", sa.LargeBinary, nullable=False),  # (D,) float32
    sa.Column("components", sa.LargeBinary, nullable=False),  # (d, D) float32
    sa.Column("centroids", sa.LargeBinary, nullable=False),  # (lists, coarse d) float32
)

place_codes = sa.Table(
    "place_codes",
    metadata,
    sa.Column("place_id", sa.BigInteger, primary_key=True, autoincrement=False),
    sa.Column("list", sa.Integer, nullable=False),  # the coarse list the place is filed in
    sa.Column("code", sa.LargeBinary, nullable=False),  # (d,) float32 reduced vector
)

MAP_TABLES: tuple[str, ...] = tuple(metadata.tables)


def keypoint_bytes(dim: int) -> int:
    """Bytes of one keypoint in its cluster's row: xy float32 x 2, descriptor and score float16."""
    return 2 * 4 + 2 * int(dim) + 2


def utc_now() -> datetime:
    """Naive UTC, the form every DateTime column holds (no time zone support needed in DuckDB)."""
    return datetime.now(UTC).replace(tzinfo=None)
