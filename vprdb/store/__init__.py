"""The map store: schema, `MapStore` (domain verbs), `MapWriter`, the in-memory global index.

SQL lives only in this package. A map is one DuckDB file by default, or any SQLAlchemy URL.
"""

from .index import GlobalIndex
from .mapstore import EXACT_INDEX_BELOW, MapStore
from .migrate import downgrade_map, upgrade_map
from .records import PlaceInfo, PlaceRecord, TraverseInfo, UtilityRows
from .writer import MapWriter

__all__ = [
    "EXACT_INDEX_BELOW",
    "GlobalIndex",
    "MapStore",
    "MapWriter",
    "PlaceInfo",
    "PlaceRecord",
    "TraverseInfo",
    "UtilityRows",
    "downgrade_map",
    "upgrade_map",
]
