"""Ground truth for evaluation: what is a correct answer for each query, read from the user's file."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import MapSettings
from ..errors import VprdbError
from ..store import MapStore


@dataclass(frozen=True)
class GroundTruth:
    """Per query file name: the correct reference sequence index ('index') or position ('metric')."""

    kind: str
    targets: dict[str, np.ndarray]

    def target(self, name: str) -> np.ndarray | None:
        return self.targets.get(name) if name in self.targets else self.targets.get(Path(name).name)


def load_ground_truth(path: str | Path) -> GroundTruth:
    """Read a GT CSV (query_image + reference_index | x,y | lat,lon) or a HEAPUtil .mat dbStruct."""
    path = Path(path)
    if not path.is_file():
        raise VprdbError(f"{path}: ground-truth file not found")
    if path.suffix.lower() == ".mat":
        from ..sources import open_source

        frames = list(open_source(str(path), mat_part="query"))
        return GroundTruth("metric", {Path(f.name).name: np.array([f.x, f.y], float) for f in frames})
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        cols = set(reader.fieldnames or [])
        if "query_image" not in cols:
            raise VprdbError(
                f"{path}: ground truth needs a 'query_image' column (has: {', '.join(sorted(cols))})"
            )
        rows = list(reader)
    if "reference_index" in cols:
        return GroundTruth(
            "index", {Path(r["query_image"]).name: np.array(int(r["reference_index"])) for r in rows}
        )
    if {"x", "y"} <= cols:
        return GroundTruth(
            "metric", {Path(r["query_image"]).name: np.array([float(r["x"]), float(r["y"])]) for r in rows}
        )
    if {"lat", "lon"} <= cols:
        return GroundTruth(
            "latlon",
            {Path(r["query_image"]).name: np.array([float(r["lat"]), float(r["lon"])]) for r in rows},
        )
    raise VprdbError(f"{path}: ground truth needs 'reference_index', 'x,y' or 'lat,lon' columns")


def default_tolerance(truth: GroundTruth, settings: MapSettings) -> float:
    """Frames for index ground truth (the GardensPoint convention, +-2), else the map's positive radius."""
    return 2.0 if truth.kind == "index" else settings.positive_radius


class Correctness:
    """Decides whether a map place is a correct answer for a query's ground truth."""

    def __init__(self, store: MapStore, gt: GroundTruth, tolerance: float, reference_traverse: str | None):
        rows = store.utility_rows(slices=False)
        self.row = {int(p): i for i, p in enumerate(rows.place_ids)}
        self.seq = rows.seq_index
        self.positions = rows.positions
        self.gt = gt
        self.tolerance = tolerance
        traverses = store.traverses()
        if gt.kind == "index":
            name = reference_traverse or traverses[0].name
            match = [t for t in traverses if t.name == name]
            if not match:
                raise VprdbError(f"{store.target}: no traverse named {name!r}")
            self.in_reference = rows.traverse_ids == match[0].id
        if gt.kind == "latlon":
            from ..geo import latlon_to_local

            origin = store.geo_origin()
            if origin is None:
                raise VprdbError(f"{store.target}: lat/lon ground truth needs a map with GPS positions")
            self.gt = GroundTruth(
                "metric", {k: np.array(latlon_to_local(v[0], v[1], origin)) for k, v in gt.targets.items()}
            )

    def flags(self, target: np.ndarray, place_ids: Sequence[int]) -> np.ndarray:
        idx = np.array([self.row[int(p)] for p in place_ids], int)
        if self.gt.kind == "index":
            return self.in_reference[idx] & (np.abs(self.seq[idx] - int(target)) <= self.tolerance)
        return np.linalg.norm(self.positions[idx] - target, axis=1) <= self.tolerance
