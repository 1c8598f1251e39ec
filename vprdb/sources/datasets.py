"""Standard VPR dataset layouts, read as they are.

- `vpr-methods`: the VPR-methods-evaluation / VPR-datasets-downloader layout, `database/` and `queries/`
  folders whose file names carry the position,
  `@UTM_east@UTM_north@UTM_zone_number@UTM_zone_letter@latitude@longitude@pano_id@tile_num@heading@pitch@
  roll@height@timestamp@note@.jpg` (any field but the first two may be empty).
- `vpr-bench`: the VPR-Bench layout, `ref/`, `query/` and `ground_truth_new.npy` beside them; its indices
  count the images of each folder in natural order (Image2 before Image10), as a folder source does.

`detect_format` tells them apart from a folder; `utm_position` reads one file name.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

from ..errors import VprdbError
from .files import list_images
from .frame import Frame

FORMATS = ("auto", "plain", "vpr-methods", "vpr-bench")
VPR_METHODS_TOLERANCE = 25.0  # metres: the layout's convention for a positive
VPR_BENCH_GT = "ground_truth_new.npy"


def utm_position(name: str) -> tuple[float, float] | None:
    """(east, north) in metres from a VPR-methods file name, or None when the name carries none."""
    base = os.path.basename(name)
    if not base.startswith("@"):
        return None
    fields = base.split("@")
    if len(fields) < 4:
        return None
    try:
        east, north = float(fields[1]), float(fields[2])
    except ValueError:
        return None
    if not (math.isfinite(east) and math.isfinite(north)):
        return None
    return east, north


def detect_format(spec: str | os.PathLike, fmt: str = "auto") -> str:
    """The layout of a frame source: 'vpr-methods', 'vpr-bench' or 'plain'; `fmt` other than auto wins.

    A folder is vpr-methods when its first image's name carries a UTM position, vpr-bench when it sits
    beside a ground_truth_new.npy.
    """
    if fmt not in FORMATS:
        raise VprdbError(f"unknown --format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if fmt != "auto":
        return fmt
    spec = os.fspath(spec)
    if not os.path.isdir(spec):
        return "plain"
    if (Path(spec).resolve().parent / VPR_BENCH_GT).is_file():
        return "vpr-bench"
    names = list_images(spec)
    if names and utm_position(names[0]) is not None:
        return "vpr-methods"
    return "plain"


def vpr_bench_ground_truth(folder: str | Path) -> Path | None:
    """The ground_truth_new.npy beside a VPR-Bench query folder, if there is one."""
    path = Path(folder).resolve().parent / VPR_BENCH_GT
    return path if path.is_file() else None


def with_utm_positions(frames: Iterator[Frame]) -> Iterator[Frame]:
    """Each frame with x, y (UTM east, north) from its file name; a name without them is a bad frame."""
    for frame in frames:
        if frame.error is not None:
            yield frame
            continue
        position = utm_position(frame.path or frame.name)
        if position is None:
            yield replace(frame, error="file name carries no UTM position (@east@north@...@.jpg)")
        else:
            yield replace(frame, x=position[0], y=position[1])
