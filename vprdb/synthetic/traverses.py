"""Traverses on disk: a folder of JPEG frames with a positions CSV, and the demo's pair with ground truth."""

from __future__ import annotations

import csv
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import VprdbError
from .config import QUERY, REFERENCE, StreetConfig, TraverseStyle
from .street import Street


@dataclass(frozen=True)
class DemoPaths:
    reference: Path
    query: Path
    ground_truth: Path


def render_traverse(street: Street, style: TraverseStyle) -> Iterator[tuple[int, np.ndarray]]:
    """Every frame of the street in `style`, in order, as (index, RGB uint8 image)."""
    for i in range(street.config.num_frames):
        yield i, street.render(i, style)


def frame_name(index: int) -> str:
    return f"frame_{index:04d}.jpg"


def write_traverse(street: Street, style: TraverseStyle, folder: Path, name: str) -> Path:
    """Write a traverse as folder/name/frame_0000.jpg ... (JPEG q=95) and positions.csv (path,x,y in metres).

    `path` is the file name relative to the CSV's folder. Returns folder/name.
    """
    out = Path(folder) / name
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, image in render_traverse(street, style):
        path = out / frame_name(i)
        if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95]):
            raise VprdbError(f"{path}: cannot write the image")
        x, y = street.position(i, style)
        rows.append((path.name, f"{x:.3f}", f"{y:.3f}"))
    with open(out / "positions.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(("path", "x", "y"))
        writer.writerows(rows)
    return out


def write_demo(
    folder: Path, config: StreetConfig = StreetConfig(), query_style: TraverseStyle = QUERY
) -> DemoPaths:
    """A reference and a query traverse of one street: folder/reference, folder/query (same route seen in
    `query_style`) and folder/ground_truth.csv (query_image, reference_index: query frame i shows
    reference place i)."""
    folder = Path(folder)
    street = Street(config)
    reference = write_traverse(street, REFERENCE, folder, "reference")
    query = write_traverse(street, query_style, folder, "query")
    gt = folder / "ground_truth.csv"
    with open(gt, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(("query_image", "reference_index"))
        writer.writerows((frame_name(i), i) for i in range(config.num_frames))
    return DemoPaths(reference, query, gt)
