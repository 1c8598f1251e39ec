"""What every engine's batch transaction does first, whatever its utility engine."""

from __future__ import annotations

from ..errors import VprdbError
from ..store import MapStore, MapWriter, PlaceRecord


def prepare_batch(
    w: MapWriter,
    store: MapStore,
    records: list[PlaceRecord],
    traverse: tuple[str, str] | None,
    origin: tuple[float, float] | None,
) -> None:
    """Inside a batch's transaction: its traverse (created when new) and the map's GPS origin."""
    if traverse is not None:
        traverse_id = w.ensure_traverse(*traverse)
        for rec in records:
            rec.traverse_id = traverse_id
    if origin is not None:
        stored = w.geo_origin()
        if stored is None:
            w.set_geo_origin(*origin)
        elif stored != origin:
            raise VprdbError(
                f"{store.target}: another writer set the map's GPS origin meanwhile; "
                "nothing of this batch was stored, run the ingest again"
            )
