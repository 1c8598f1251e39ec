"""Frame sources: where the images of a traverse or a query stream come from.

`open_source(spec)` tells the kind from the spec: `-` (image paths on stdin), a folder (natural order,
optionally watched with `follow=True`), a glob pattern, a video file, a CSV manifest, a HEAPUtil /
pytorch-NetVlad `.mat` dbStruct, or a single image; `layout="vpr-methods"` takes each frame's position
from its file name (`datasets.py`: the standard dataset layouts and their detection). With `live=True`
it reads a camera, a stream URL or a video file live (`live.py`: the newest frame, `dropped` counted);
a live spec without it is refused. Problems with the
source as a whole raise a one-line `VprdbError` at once; a frame that cannot be read (missing file,
position missing or NaN, path outside the manifest folder) is yielded with `error` set, so that the
pipeline can report it, count it and go on.
Decoding is not done here (see `images.decode_image`), except for video and live frames.
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TextIO

from ..errors import VprdbError
from .datasets import (
    FORMATS,
    VPR_METHODS_TOLERANCE,
    detect_format,
    utm_position,
    vpr_bench_ground_truth,
    with_utm_positions,
)
from .files import folder_frames, glob_frames, list_images, path_frames, stdin_paths
from .frame import IMAGE_EXTENSIONS, OUTSIDE, Frame, display_name, is_image_name, natural_key, read_file
from .live import Backoff, LiveFrames, is_live, live_frames, live_name
from .manifest import PositionTable, manifest_frames
from .mat import MatStruct, mat_frames, read_mat_struct
from .video import VIDEO_EXTENSIONS, video_frames

GLOB_CHARS = frozenset("*?[")

__all__ = [
    "FORMATS",
    "GLOB_CHARS",
    "IMAGE_EXTENSIONS",
    "OUTSIDE",
    "VIDEO_EXTENSIONS",
    "VPR_METHODS_TOLERANCE",
    "Backoff",
    "Frame",
    "LiveFrames",
    "MatStruct",
    "PositionTable",
    "detect_format",
    "display_name",
    "is_image_name",
    "is_live",
    "live_name",
    "list_images",
    "natural_key",
    "open_source",
    "read_file",
    "read_mat_struct",
    "utm_position",
    "vpr_bench_ground_truth",
]


def _joined(frames: Iterator[Frame], table: PositionTable | None, named: bool = False) -> Iterator[Frame]:
    if named:
        return with_utm_positions(frames)
    return frames if table is None else (table.join(f) for f in frames)


def open_source(
    spec: str | os.PathLike,
    *,
    every: int = 1,
    positions: str | Path | None = None,
    follow: bool = False,
    allow_outside: bool = False,
    mat_part: str = "db",
    images_root: str | Path | None = None,
    stdin: TextIO | None = None,
    poll_s: float = 0.5,
    stop: threading.Event | None = None,
    layout: str = "plain",
    live: bool = False,
    live_fps: float | None = None,
    notify: Callable[[str], None] | None = None,
) -> Iterator[Frame]:
    """Frames of SOURCE in order; source-level problems raise VprdbError here, before any frame.

    `every=N` keeps frames 0, N, 2N, ... of the source; `positions` joins a CSV of positions by file
    name (folder, glob, stdin, video, image); `follow` keeps watching a folder until `stop` is set or
    Ctrl-C; `mat_part` picks the reference ("db") or query list of a .mat file, whose image paths are
    relative to `images_root` (default: the .mat file's folder); `layout` (one of FORMATS, 'auto'
    detects it) 'vpr-methods' reads positions from the file names (folder, glob, stdin, image).
    `live` reads a camera, a stream URL or a video file (paced at `live_fps` frames/s) as `LiveFrames`,
    until `stop` is set; `notify` gets its one-line notes (a lost stream being reopened).
    """
    if every < 1:
        raise VprdbError(f"every must be >= 1 (got {every})")
    spec = os.fspath(spec)
    if live or is_live(spec):
        return _live(spec, live, every, positions, follow, layout, live_fps, stop, notify)
    suffix = os.path.splitext(spec)[1].lower()
    if positions is not None and suffix in (".csv", ".mat"):
        raise VprdbError(f"{display_name(spec)}: carries its own positions; drop --positions")
    # a --positions file is the user's own answer: detection only names the layout when there is none
    named = (layout if positions is not None else detect_format(spec, layout)) == "vpr-methods"
    if named and (positions is not None or suffix in (".csv", ".mat", *VIDEO_EXTENSIONS)):
        raise VprdbError(
            f"{display_name(spec)}: the vpr-methods layout takes positions from image file names "
            "(a folder of @east@north@...@.jpg files, without --positions)"
        )
    table = PositionTable(positions) if positions is not None else None
    if follow and not os.path.isdir(spec):
        raise VprdbError(f"{display_name(spec)}: --follow needs a folder")
    if spec == "-":
        stream = stdin if stdin is not None else sys.stdin
        return _joined(path_frames(stdin_paths(stream), every), table, named)
    if os.path.isdir(spec):
        return _joined(folder_frames(spec, every, follow, poll_s, stop), table, named)
    if os.path.isfile(spec):
        if suffix == ".csv":
            return manifest_frames(Path(spec), every, allow_outside)
        if suffix == ".mat":
            return mat_frames(Path(spec), mat_part, images_root, every, allow_outside)
        if suffix in VIDEO_EXTENSIONS:
            return _joined(video_frames(spec, every), table)
        if suffix in IMAGE_EXTENSIONS:
            return _joined(path_frames([spec], every), table, named)
        raise VprdbError(
            f"{display_name(spec)}: unsupported source (a folder, glob, video, .csv, .mat, image or '-')"
        )
    if GLOB_CHARS & set(spec):
        return _joined(glob_frames(spec, every), table, named)
    raise VprdbError(f"{display_name(spec)}: no such file or folder")


def _live(spec, live, every, positions, follow, layout, fps, stop, notify) -> LiveFrames:
    name = live_name(spec)
    if not live:
        raise VprdbError(f"{name}: a camera or stream is a live source; `vprdb query` reads it")
    refused = {
        "--every": every != 1,
        "--positions": positions is not None,
        "--follow": follow,
        "--format": layout not in ("plain", "auto"),
    }
    for option, given in refused.items():
        if given:
            raise VprdbError(f"{name}: {option} does not apply to a live source (it takes the newest frame)")
    return live_frames(spec, fps=fps, stop=stop, notify=notify)
