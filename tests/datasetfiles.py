"""Small datasets in the standard VPR layouts, written from the synthetic street for the tests."""

from __future__ import annotations

import csv
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vprdb.synthetic import StreetConfig, frame_name, write_demo

UTM_EAST, UTM_NORTH = 500000.0, 4100000.0
STEP_M = 10.0  # metres between frames in the names: 25 m positives are the frames within 2


def utm_name(index: int, pano: str = "") -> str:
    """A VPR-methods file name for frame `index`, with the fields other than the position mostly empty."""
    east, north = UTM_EAST + STEP_M * index, UTM_NORTH
    return f"@{east:.2f}@{north:.2f}@33@T@37.0@15.0@{pano}@@@@@@@@.jpg"


@dataclass(frozen=True)
class Dataset:
    root: Path
    reference: Path
    query: Path


def write_vpr_methods(root: Path, frames: int = 8, seed: int = 3) -> Dataset:
    """root/database and root/queries: the synthetic street with UTM positions in the file names."""
    demo = write_demo(root / "demo", StreetConfig(seed=seed, num_frames=frames))
    out = {}
    for part, src in (("database", demo.reference), ("queries", demo.query)):
        (root / part).mkdir(parents=True)
        for i in range(frames):
            shutil.copy(src / frame_name(i), root / part / utm_name(i))
        out[part] = root / part
    shutil.rmtree(root / "demo")
    return Dataset(root, out["database"], out["queries"])


def write_vpr_bench(root: Path, frames: int = 8, seed: int = 3) -> Dataset:
    """root/ref, root/query (images named 0.jpg .. so that natural order matters) and
    ground_truth_new.npy listing each query's positives: its own index and the next one."""
    demo = write_demo(root / "demo", StreetConfig(seed=seed, num_frames=frames))
    for part, src in (("ref", demo.reference), ("query", demo.query)):
        (root / part).mkdir(parents=True)
        for i in range(frames):
            shutil.copy(src / frame_name(i), root / part / f"{i}.jpg")
    shutil.rmtree(root / "demo")
    rows = np.empty((frames, 2), dtype=object)
    for i in range(frames):
        rows[i, 0], rows[i, 1] = i, [j for j in (i, i + 1) if j < frames]
    np.save(root / "ground_truth_new.npy", rows, allow_pickle=True)
    return Dataset(root, root / "ref", root / "query")


def write_positives_csv(path: Path, positives: dict[str, list[int]]) -> Path:
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(("query_image", "reference_indices"))
        writer.writerows((name, " ".join(map(str, ids))) for name, ids in positives.items())
    return path
