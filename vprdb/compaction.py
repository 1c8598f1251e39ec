"""Compaction: delete the keypoints a selection mode never reads, so its storage saving is on disk.

An ES+PS query reads only each place's kept clusters; the rest of the keypoints sit in the map unread.
`compact` takes the selection the query makes (`UtilityView.kept_masks` under the map's current utility)
and drops the other clusters' keypoint rows, one transaction per batch of places: a killed run leaves
every place untouched or compacted. The utility is computed from residuals, not keypoints, so a re-run
selects the same clusters and drops nothing more; afterwards a vanilla query reads exactly what an ES+PS
query of the original map read. Places ingested later change the utility of the old ones: compacting
again keeps, of each old place, what the new selection keeps of what is left.

With a keypoint budget (`max_keypoints`) each place keeps, of what the mode keeps (every keypoint under
vanilla), at most that many: its strongest by detection score. A re-run with the same budget changes
nothing. Below 0.6 of the keypoints the scores keep more of the recall than a smaller top X does
(docs/selection-budget.md).

DuckDB does not shrink a file on DELETE (later writes reuse the freed blocks); `copy_map` into a new
file writes only the rows that are left.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .config import SOFT_CUTS, UTILITY_MODES
from .errors import VprdbError
from .store import MapStore

Progress = Callable[[int, int], None]  # (places compacted so far, places to compact)


@dataclass
class CompactionReport:
    map: str
    mode: str
    top_x: int | None
    dry_run: bool
    max_keypoints: int | None = None
    places: int = 0
    places_changed: int = 0  # places that lose keypoints (or lost them, unless a dry run)
    keypoints_before: int = 0
    keypoints_after: int = 0
    bytes_per_keypoint: int = 0
    file_bytes_before: int | None = None  # DuckDB maps only
    file_bytes_after: int | None = None
    seconds: float = 0.0

    def keypoint_bytes_per_place(self, keypoints: int) -> float:
        return keypoints * self.bytes_per_keypoint / self.places if self.places else 0.0

    @property
    def ratio(self) -> float:
        return self.keypoints_after / self.keypoints_before if self.keypoints_before else 1.0

    def as_dict(self) -> dict:
        return {
            **asdict(self),
            "keypoint_bytes_per_place_before": round(self.keypoint_bytes_per_place(self.keypoints_before), 1),
            "keypoint_bytes_per_place_after": round(self.keypoint_bytes_per_place(self.keypoints_after), 1),
            "ratio": round(self.ratio, 4),
            "seconds": round(self.seconds, 3),
        }


def dropped_clusters(counts: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """(N, K) bool: the clusters that hold keypoints the selection does not keep."""
    return (np.asarray(counts) > 0) & ~np.asarray(kept, bool)


def compact(
    store: MapStore,
    mode: str = "es+ps",
    top_x: int | None = None,
    *,
    max_keypoints: int | None = None,
    dry_run: bool = False,
    batch_size: int = 64,
    progress: Progress | None = None,
) -> CompactionReport:
    """Drop every place's keypoints outside the clusters `mode` keeps, and beyond its `max_keypoints`
    strongest of those; a dry run only counts them."""
    if max_keypoints is not None and max_keypoints < 1:
        raise VprdbError(f"--max-keypoints must be >= 1 (got {max_keypoints}; 0 would delete every keypoint)")
    if mode == "vanilla" and max_keypoints is None:
        raise VprdbError("vanilla keeps every keypoint: compact with a selection mode or --max-keypoints")
    if mode in SOFT_CUTS:
        raise VprdbError(
            f"{mode} drops no cluster of its own: it weighs the keypoints {SOFT_CUTS[mode]} keeps "
            f"(compact with --mode {SOFT_CUTS[mode]}; vanilla keeps every keypoint)"
        )
    if mode not in UTILITY_MODES and mode != "vanilla":
        raise VprdbError(
            f"compaction mode must be one of {', '.join(UTILITY_MODES)}, or vanilla with --max-keypoints "
            f"(got {mode!r})"
        )
    if top_x is not None and top_x < 1:
        raise VprdbError(f"top X must be >= 1 for compaction (got {top_x}; 0 would delete every keypoint)")
    if batch_size < 1:
        raise VprdbError(f"batch size must be >= 1 (got {batch_size})")
    if store.readonly and not dry_run:
        raise VprdbError(f"map {store.target} is open read-only; compaction deletes keypoints in place")
    start = time.perf_counter()
    report = CompactionReport(
        store.target, mode, top_x, dry_run, max_keypoints, file_bytes_before=store.file_bytes()
    )
    place_ids, counts = store.keypoint_counts()
    report.places = len(place_ids)
    report.bytes_per_keypoint = store.bytes_per_keypoint()
    report.keypoints_before = int(counts.sum())
    if mode == "vanilla":
        kept = np.ones(counts.shape, bool)
    elif report.places:
        with store.hold():  # a sampled map's places are estimated here, in blocks: one connection
            view = store.utility_view()
            kept = view.kept_masks(mode, top_x)[[view.row[int(p)] for p in place_ids]]
    else:
        kept = np.zeros(counts.shape, bool)
    dropped = dropped_clusters(counts, kept)
    left = (counts * ~dropped).sum(axis=1)
    if max_keypoints is not None:
        over = left > max_keypoints
        left = np.minimum(left, max_keypoints)
    else:
        over = np.zeros(len(left), bool)
    changed = np.flatnonzero(dropped.any(axis=1) | over)
    report.places_changed = len(changed)
    report.keypoints_after = int(left.sum())
    if not dry_run:
        for i in range(0, len(changed), batch_size):
            rows = changed[i : i + batch_size]
            with store.writer() as w:
                if max_keypoints is None:
                    w.drop_keypoints(place_ids[rows], dropped[rows])
                else:
                    w.keep_strongest_keypoints(place_ids[rows], kept[rows], max_keypoints)
            if progress is not None:
                progress(i + len(rows), len(changed))
        ids_now, counts_now = store.keypoint_counts()
        report.keypoints_after = int(counts_now[np.isin(ids_now, place_ids)].sum())
        report.file_bytes_after = store.file_bytes()
    report.seconds = time.perf_counter() - start
    return report


def compact_map(
    target: str | Path,
    mode: str = "es+ps",
    top_x: int | None = None,
    *,
    max_keypoints: int | None = None,
    dry_run: bool = False,
    batch_size: int = 64,
    progress: Progress | None = None,
) -> CompactionReport:
    """`compact` on the map at `target` (opened read-only for a dry run)."""
    with MapStore.open(target, readonly=dry_run) as store:
        return compact(
            store,
            mode,
            top_x,
            max_keypoints=max_keypoints,
            dry_run=dry_run,
            batch_size=batch_size,
            progress=progress,
        )
