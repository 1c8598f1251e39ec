"""Where the real data sets lie, for the tests and the benchmarks: the folder named by VPRDB_DATA, by
default `shared/data` beside the repository's own folder. Nothing here checks that they are present."""

from __future__ import annotations

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("VPRDB_DATA") or REPO.parent / "shared" / "data")
GARDENS = DATA / "gardens_point_walking"
NORDLAND = DATA / "nordland_summer_winter"
