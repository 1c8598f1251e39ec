"""Ground truth for evaluation: what is a correct answer for each query, read from the user's file."""

from __future__ import annotations

import math
import pickle
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import MapSettings
from ..errors import VprdbError
from ..sources import (
    VPR_METHODS_TOLERANCE,
    detect_format,
    display_name,
    list_images,
    utm_position,
    vpr_bench_ground_truth,
)
from ..sources.manifest import read_table
from ..store import MapStore


@dataclass(frozen=True)
class GroundTruth:
    """Per query file name: the correct reference sequence indices ('index') or position ('metric').

    An index target is one index (within the tolerance) or the array of every positive index;
    `tolerance` is what the source says a positive is, when it says (None: the map's convention).
    """

    kind: str
    targets: dict[str, np.ndarray]
    tolerance: float | None = None

    def target(self, name: str) -> np.ndarray | None:
        return self.targets.get(name) if name in self.targets else self.targets.get(Path(name).name)


def load_ground_truth(
    path: str | Path | None, queries: str | Path | None = None, fmt: str = "auto"
) -> GroundTruth:
    """Read the ground truth of a query source.

    `path`: a GT CSV (query_image + reference_index | reference_indices | x,y | lat,lon), a HEAPUtil .mat
    dbStruct or a VPR-Bench ground_truth_new.npy (its query indices count the `queries` folder's images).
    None reads it from the query layout (`fmt`, detected when 'auto'): positions in vpr-methods file
    names, or the ground_truth_new.npy beside a VPR-Bench query folder.
    """
    layout = detect_format(queries, fmt) if queries is not None else fmt
    if path is None:
        if layout == "vpr-methods":
            return _utm_names_truth(queries)
        found = vpr_bench_ground_truth(queries) if layout == "vpr-bench" and queries is not None else None
        if found is None:
            raise VprdbError(
                f"{queries}: no ground truth (give --gt: a CSV, a .mat or a ground_truth_new.npy; or name "
                "the queries @east@north@...@.jpg as the vpr-methods layout does)"
            )
        path = found
    path = Path(path)
    if not path.is_file():
        raise VprdbError(f"{display_name(str(path))}: ground-truth file not found")
    if path.suffix.lower() == ".npy":
        if queries is None or not Path(queries).is_dir():
            raise VprdbError(f"{path}: VPR-Bench ground truth needs the query folder its indices count")
        return _vpr_bench_truth(path, Path(queries))
    if path.suffix.lower() == ".mat":
        from ..sources import open_source

        frames = list(open_source(str(path), mat_part="query"))
        return GroundTruth("metric", {Path(f.name).name: np.array([f.x, f.y], float) for f in frames})
    return _csv_truth(path)


def _csv_truth(path: Path) -> GroundTruth:
    """A GT CSV. A row that does not read (an index that is no integer, a position that is no finite
    number, a query listed twice with two answers) refuses the file, naming the line: a recall measured
    against part of the ground truth would look like a result."""
    header, rows = read_table(path)
    shown = display_name(str(path))
    if "query_image" not in header:
        raise VprdbError(
            f"{shown}: ground truth needs a 'query_image' column (has: {', '.join(sorted(header))})"
        )
    tolerance = None
    if "reference_indices" in header:
        kind, parse, tolerance = "index", _index_list, 0.0
    elif "reference_index" in header:
        kind, parse = "index", _index
    elif {"x", "y"} <= set(header):
        kind, parse = "metric", lambda row: _position(row, "x", "y")
    elif {"lat", "lon"} <= set(header):
        kind, parse = "latlon", _latlon
    else:
        raise VprdbError(
            f"{shown}: ground truth needs 'reference_index', 'reference_indices', 'x,y' or 'lat,lon' columns"
        )
    targets: dict[str, np.ndarray] = {}
    for line, row in rows:
        name = Path((row.get("query_image") or "").strip()).name
        try:
            if not name:
                raise ValueError("query_image is empty")
            target = parse(row)
        except ValueError as e:
            raise VprdbError(f"{shown}: line {line}: {e}") from None
        if name in targets and not np.array_equal(targets[name], target):
            raise VprdbError(f"{shown}: line {line}: {display_name(name)} is listed twice, with two answers")
        targets[name] = target
    return GroundTruth(kind, targets, tolerance=tolerance)


def _whole(raw: str, column: str) -> int:
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value == int(value) and value >= 0):
        raise ValueError(f"{column} {raw!r} is not a whole number >= 0")
    return int(value)


def _index(row: dict[str, str]) -> np.ndarray:
    return np.array(_whole((row.get("reference_index") or "").strip(), "reference_index"))


def _index_list(row: dict[str, str]) -> np.ndarray:
    """A cell of space-separated reference indices; an empty cell is a query with no positive."""
    cell = row.get("reference_indices") or ""
    try:
        return np.array([_whole(t, "reference index") for t in cell.split()], int)
    except ValueError:
        raise ValueError(
            f"reference_indices must be integers >= 0 separated by spaces (got {cell!r})"
        ) from None


def _finite(row: dict[str, str], column: str) -> float:
    raw = (row.get(column) or "").strip()
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"{column} {raw!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"{column} is {raw}")
    return value


def _position(row: dict[str, str], a: str, b: str) -> np.ndarray:
    return np.array([_finite(row, a), _finite(row, b)])


def _latlon(row: dict[str, str]) -> np.ndarray:
    lat, lon = _position(row, "lat", "lon")
    if not (-90 <= lat <= 90 and -180 <= lon <= 360):
        raise ValueError(f"lat/lon out of range ({lat}, {lon})")
    return np.array([lat, lon])


def _utm_names_truth(queries: str | Path | None) -> GroundTruth:
    """Each query's UTM position from its vpr-methods file name; positives within 25 m by convention."""
    if queries is None or not Path(queries).is_dir():
        raise VprdbError(f"{queries}: the vpr-methods ground truth is read from a folder of query images")
    targets = {}
    for name in list_images(queries):
        position = utm_position(name)
        if position is not None:
            targets[name] = np.array(position, float)
    if not targets:
        raise VprdbError(f"{queries}: no image file name carries a UTM position (@east@north@...@.jpg)")
    return GroundTruth("metric", targets, tolerance=VPR_METHODS_TOLERANCE)


def _vpr_bench_truth(path: Path, queries: Path) -> GroundTruth:
    """ground_truth_new.npy: one row per query, [query index, list of positive reference indices]."""
    try:
        table = np.load(path, allow_pickle=True)  # the format is a pickled object array
    except (OSError, ValueError, EOFError, pickle.UnpicklingError):
        raise VprdbError(f"{path}: not a readable .npy file (VPR-Bench's ground_truth_new.npy)") from None
    names = list_images(queries)
    targets = {}
    for row_number, row in enumerate(table):
        try:
            query_index = int(row[0])
            positives = np.atleast_1d(np.asarray(row[1], dtype=int)).ravel()
        except (TypeError, ValueError, IndexError):
            raise VprdbError(
                f"{path}: row {row_number} is not [query index, list of reference indices]"
            ) from None
        if not 0 <= query_index < len(names):
            raise VprdbError(
                f"{path}: row {row_number} names query {query_index}, but {queries} has {len(names)} images"
            )
        targets[names[query_index]] = positives
    return GroundTruth("index", targets, tolerance=0.0)


def default_tolerance(truth: GroundTruth, settings: MapSettings) -> float:
    """The source's own convention if it has one; else frames for a single reference index (the
    GardensPoint convention, +-2), or the map's positive radius for positions."""
    if truth.tolerance is not None:
        return truth.tolerance
    return 2.0 if truth.kind == "index" else settings.positive_radius


ALL_TRAVERSES = "all"  # --traverse all: an index names the same place on every aligned traverse


def _reference_places(
    store: MapStore, traverse_ids: np.ndarray, seq_index: np.ndarray, reference: str | None
) -> np.ndarray:
    """(N,) bool: the places an index ground truth's reference indices count.

    One traverse (by name; None: the first), or with `ALL_TRAVERSES` every traverse, which must then be
    aligned: frame i of each taken at the same place. Sequence indices keep a frame's rank in its source
    (a skipped frame leaves a gap), so aligned traverses end at the same index; where their last indices
    differ, index i may be a different place on each (another frame rate, another start) and the map is
    refused.
    """
    traverses = [t for t in store.traverses() if t.place_count]
    if reference != ALL_TRAVERSES:
        name = reference or store.traverses()[0].name
        match = [t for t in store.traverses() if t.name == name]
        if not match:
            raise VprdbError(f"{store.target}: no traverse named {name!r}")
        return traverse_ids == match[0].id
    last = {t.name: int(seq_index[traverse_ids == t.id].max()) for t in traverses}
    if len(set(last.values())) > 1:
        ends = ", ".join(f"{name} at frame {end}" for name, end in last.items())
        raise VprdbError(
            f"{store.target}: --traverse all needs aligned traverses (frame i of each at the same place), "
            f"but they end at different frames ({ends}); name one traverse instead"
        )
    return np.ones(len(traverse_ids), bool)


class Correctness:
    """Decides whether a map place is a correct answer for a query's ground truth."""

    def __init__(self, store: MapStore, gt: GroundTruth, tolerance: float, reference_traverse: str | None):
        rows = store.utility_rows(slices=False)
        self.row = {int(p): i for i, p in enumerate(rows.place_ids)}
        self.seq = rows.seq_index
        self.positions = rows.positions
        self.gt = gt
        self.tolerance = tolerance
        if gt.kind == "index":
            self.in_reference = _reference_places(
                store, rows.traverse_ids, rows.seq_index, reference_traverse
            )
        if gt.kind == "latlon":
            from ..geo import latlon_to_local

            origin = store.geo_origin()
            if origin is None:
                raise VprdbError(f"{store.target}: lat/lon ground truth needs a map with GPS positions")
            self.gt = GroundTruth(
                "metric", {k: np.array(latlon_to_local(v[0], v[1], origin)) for k, v in gt.targets.items()}
            )

    def target(self, name: str) -> np.ndarray | None:
        """A query's target in the map's terms (lat/lon ground truth as the map's local metres)."""
        return self.gt.target(name)

    def flags(self, target: np.ndarray, place_ids: Sequence[int]) -> np.ndarray:
        idx = np.array([self.row[int(p)] for p in place_ids], int)
        if self.gt.kind == "index":
            targets = np.atleast_1d(target)
            if targets.size == 0:  # a query whose place the reference never saw: every answer is wrong
                return np.zeros(len(idx), bool)
            near = np.abs(self.seq[idx][:, None] - targets[None, :]).min(axis=1) <= self.tolerance
            return self.in_reference[idx] & near
        return np.linalg.norm(self.positions[idx] - target, axis=1) <= self.tolerance
