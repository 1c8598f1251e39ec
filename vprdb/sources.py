"""Frame sources: where the images of a traverse or a query stream come from.

`open_source(spec)` tells the kind from the spec: `-` (image paths on stdin), a folder (natural order,
optionally watched with `follow=True`), a glob pattern, a video file, a CSV manifest, a HEAPUtil /
pytorch-NetVlad `.mat` dbStruct, or a single image. Problems with the source as a whole raise a one-line
`VprdbError` at once; a frame that cannot be read (missing file, position missing or NaN, path outside the
manifest folder) is yielded with `error` set, so that the pipeline can report it, count it and go on.
Decoding is not done here (see `images.decode_image`), except for video frames.
"""

from __future__ import annotations

import csv
import glob
import io
import math
import os
import re
import sys
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import TextIO

import cv2
import numpy as np

from .errors import VprdbError

IMAGE_EXTENSIONS = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"})
VIDEO_EXTENSIONS = frozenset({".mp4", ".avi", ".mov", ".mkv", ".webm"})
GLOB_CHARS = frozenset("*?[")
OUTSIDE = "outside the manifest folder (use --allow-outside)"
_ALIASES = {"latitude": "lat", "longitude": "lon", "lng": "lon", "easting": "x", "northing": "y"}
_PAIRS = (("x", "y"), ("lat", "lon"))


@dataclass
class Frame:
    """One frame of a source; `index` is its rank in the whole source, before `every` thinned it."""

    index: int
    name: str  # display name, printable: file name, manifest entry, or "clip.mp4#000120"
    path: str | None = None  # the original path (non-UTF-8 bytes kept as surrogate escapes)
    data: bytes | None = None  # the encoded file's bytes; None for video frames
    image: np.ndarray | None = None  # RGB uint8 for video frames
    x: float | None = None
    y: float | None = None
    lat: float | None = None
    lon: float | None = None
    timestamp: float | None = None  # seconds (Unix time, or offset into a video)
    error: str | None = None  # the reason this frame cannot be used; report as f"{name}: {error}"


@dataclass(frozen=True)
class MatStruct:
    """The image lists and positions of a HEAPUtil / pytorch-NetVlad dbStruct file."""

    db_images: list[str]
    db_positions: np.ndarray  # (numDb, 2) metres (UTM easting, northing)
    query_images: list[str]
    query_positions: np.ndarray  # (numQ, 2)
    pos_dist_thr: float | None  # the dataset's positive radius in metres


def display_name(name: str) -> str:
    """A printable form of a file name: bytes that are not UTF-8 are shown as \\xNN escapes."""
    return os.fsencode(name).decode("utf-8", "backslashreplace")


def natural_key(name: str) -> tuple:
    """Sort key that puts Image2 before Image10 (case-insensitive, digit runs compared as numbers)."""
    parts = re.split(r"(\d+)", name.casefold())
    return tuple(int(p) if i % 2 else p for i, p in enumerate(parts)), name


def is_image_name(name: str) -> bool:
    base = os.path.basename(name)
    return not base.startswith(".") and os.path.splitext(base)[1].lower() in IMAGE_EXTENSIONS


def read_file(path: str) -> tuple[bytes | None, str | None]:
    """(bytes, None) or (None, one-line reason)."""
    try:
        with open(path, "rb") as f:
            return f.read(), None
    except FileNotFoundError:
        return None, "file not found"
    except IsADirectoryError:
        return None, "is a folder, not an image file"
    except PermissionError:
        return None, "permission denied"
    except OSError as e:
        return None, f"cannot read ({e.strerror or e})"


# --- tables: CSV manifests and position files ----------------------------------------------------


def _read_csv(path: Path) -> tuple[list[str], list[tuple[int, dict[str, str]]]]:
    """Header (lower-case, aliases folded) and the non-blank rows with their line numbers."""
    shown = display_name(str(path))
    try:
        text = path.read_bytes().decode("utf-8-sig", "surrogateescape")
    except OSError as e:
        raise VprdbError(f"{shown}: cannot read ({e.strerror or e})") from None
    reader = csv.reader(io.StringIO(text))
    try:
        header = next(reader, None)
        if not header:
            raise VprdbError(f"{shown}: empty CSV file (a header line is needed)")
        header = [_ALIASES.get(h.strip().casefold(), h.strip().casefold()) for h in header]
        rows = [
            (reader.line_num, dict(zip(header, r, strict=False))) for r in reader if any(c.strip() for c in r)
        ]
    except csv.Error as e:
        raise VprdbError(f"{shown}: not a readable CSV file ({e})") from None
    for a, b in _PAIRS:
        if (a in header) != (b in header):
            have, missing = (a, b) if a in header else (b, a)
            raise VprdbError(f"{shown}: column '{have}' without '{missing}'")
    return header, rows


def _number(row: dict[str, str], column: str) -> float:
    raw = (row.get(column) or "").strip()
    if not raw:
        raise ValueError(f"missing position ({column} is empty)")
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"bad {column} value {raw!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"position {column} is {raw}")
    return value


def _timestamp(raw: str) -> float:
    try:
        return float(raw)
    except ValueError:
        pass
    try:
        moment = datetime.fromisoformat(raw)
    except ValueError:
        raise ValueError(f"bad timestamp {raw!r} (seconds or ISO 8601)") from None
    return (moment if moment.tzinfo else moment.replace(tzinfo=UTC)).timestamp()


def _row_fields(row: dict[str, str], header: list[str]) -> dict[str, float]:
    """Position and timestamp of one table row; ValueError with the reason when one is unusable."""
    fields: dict[str, float] = {}
    for a, b in _PAIRS:
        if a in header:
            fields[a], fields[b] = _number(row, a), _number(row, b)
    if "lat" in fields and not (-90 <= fields["lat"] <= 90 and -180 <= fields["lon"] <= 360):
        raise ValueError(f"lat/lon out of range ({fields['lat']}, {fields['lon']})")
    raw = (row.get("timestamp") or "").strip()
    if raw:
        fields["timestamp"] = _timestamp(raw)
    return fields


def _with_fields(frame: Frame, row: dict[str, str], header: list[str]) -> Frame:
    try:
        return replace(frame, **_row_fields(row, header))
    except ValueError as e:
        return replace(frame, error=str(e))


def _inside(path: str, root: str) -> bool:
    return os.path.commonpath([path, root]) == root


def _entry_frames(
    entries: Iterable[tuple[int, str, dict]], root: str, every: int, allow_outside: bool
) -> Iterator[Frame]:
    """Frames of paths listed relative to `root` (manifest rows, .mat lists), read and contained."""
    real_root = os.path.realpath(root)
    for index, entry, fields in entries:
        if index % every:
            continue
        frame = Frame(index=index, name=display_name(entry) or f"entry {index}", **fields)
        if not entry:
            yield replace(frame, error="empty path")
            continue
        frame.path = os.path.normpath(os.path.join(root, entry))
        resolved = os.path.realpath(frame.path)
        if not allow_outside and not _inside(resolved, real_root):
            frame.error = OUTSIDE
        if frame.error is None:
            frame.data, frame.error = read_file(resolved)
        yield frame


def _manifest(path: Path, every: int, allow_outside: bool) -> Iterator[Frame]:
    header, rows = _read_csv(path)
    if "path" not in header:
        raise VprdbError(f"{display_name(str(path))}: no 'path' column (columns: {', '.join(header)})")

    def entries():
        for index, (_, row) in enumerate(rows):
            entry = (row.get("path") or "").strip()
            try:
                yield index, entry, _row_fields(row, header)
            except ValueError as e:
                yield index, entry, {"error": str(e)}

    return _entry_frames(entries(), str(path.parent), every, allow_outside)


class PositionTable:
    """A `--positions` CSV: positions joined to frames by file name."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.shown = display_name(str(self.path))
        self.header, rows = _read_csv(self.path)
        key = "path" if "path" in self.header else "name" if "name" in self.header else None
        if key is None:
            raise VprdbError(f"{self.shown}: no 'path' or 'name' column (columns: {', '.join(self.header)})")
        if not any(a in self.header for a, _ in _PAIRS):
            raise VprdbError(f"{self.shown}: no position columns (x,y or lat,lon)")
        self.rows: dict[str, dict[str, str]] = {}
        for line, row in rows:
            name = os.path.basename((row.get(key) or "").strip())
            if name in self.rows:
                raise VprdbError(f"{self.shown}: line {line}: {display_name(name)} is listed twice")
            self.rows[name] = row

    def join(self, frame: Frame) -> Frame:
        if frame.error is not None:
            return frame
        key = frame.name if frame.image is not None else os.path.basename(frame.path or frame.name)
        row = self.rows.get(key)
        if row is None:
            return replace(frame, error=f"no position in {os.path.basename(self.shown)}")
        return _with_fields(frame, row, self.header)


# --- HEAPUtil / pytorch-NetVlad .mat -------------------------------------------------------------


def _mat_strings(value, shown: str, field: str) -> list[str]:
    """Image paths from a char matrix (rows padded with spaces) or a cell array of strings."""
    array = np.asarray(value)
    if array.dtype.kind == "U":
        return [str(s).strip() for s in array.reshape(-1)]
    if array.dtype == object:
        return [s for item in array.reshape(-1) for s in _mat_strings(item, shown, field)]
    raise VprdbError(f"{shown}: {field} is not a list of image paths")


def _mat_positions(value, count: int, prefer_rows: bool, shown: str, field: str) -> np.ndarray:
    """(count, 2) positions from an (N, 2) or (2, N) array (pytorch-NetVlad stores utmDb as 2 x N)."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise VprdbError(f"{shown}: {field} is not numeric") from None
    if array.ndim == 2 and array.shape == (count, 2) and (prefer_rows or array.shape != (2, count)):
        return array
    if array.ndim == 2 and array.shape == (2, count):
        return array.T.copy()
    raise VprdbError(f"{shown}: {field} has shape {array.shape}, expected ({count}, 2) for {count} images")


def read_mat_struct(path: str | Path) -> MatStruct:
    """Read a dbStruct `.mat` file in either layout.

    HEAPUtil's dataset-mat-files hold a cell array [dbImage, locDb, qImage, locQ, numDb, numQ,
    posDistThr, posDistSqThr] with N x 2 positions; pytorch-NetVlad's Pittsburgh/Tokyo files hold a
    struct with fields whichSet, dbImage, utmDb, qImage, utmQ, numDb, numQ, posDistThr, ... with 2 x N.
    """
    import scipy.io

    shown = display_name(str(path))
    try:
        mat = scipy.io.loadmat(str(path))
    except NotImplementedError:
        raise VprdbError(f"{shown}: MATLAB v7.3 (HDF5) files are not supported; re-save with -v7") from None
    except Exception as e:  # scipy raises ValueError, TypeError, OSError... for files that are not .mat
        raise VprdbError(f"{shown}: not a readable MATLAB .mat file ({str(e).splitlines()[0]})") from None
    if "dbStruct" not in mat:
        keys = ", ".join(k for k in mat if not k.startswith("__"))
        raise VprdbError(f"{shown}: no dbStruct variable (variables: {keys})")
    struct = mat["dbStruct"]
    if struct.dtype.names:  # MATLAB struct (pytorch-NetVlad)
        record = struct.reshape(-1)[0]
        names = struct.dtype.names

        def field(*candidates):
            for name in candidates:
                if name in names:
                    return record[name]
            raise VprdbError(f"{shown}: dbStruct has no field {candidates[0]}")

        db, db_pos, q, q_pos = (
            field("dbImage"),
            field("utmDb", "locDb"),
            field("qImage"),
            field("utmQ", "locQ"),
        )
        threshold = record["posDistThr"] if "posDistThr" in names else None
        prefer_rows = False
    else:  # cell array (HEAPUtil)
        cells = struct.reshape(-1)
        if struct.dtype != object or len(cells) < 4:
            raise VprdbError(f"{shown}: dbStruct is neither a struct nor a HEAPUtil cell array")
        db, db_pos, q, q_pos = cells[:4]
        threshold = cells[6] if len(cells) > 6 else None
        prefer_rows = True
    db_images, query_images = _mat_strings(db, shown, "dbImage"), _mat_strings(q, shown, "qImage")
    threshold = (
        float(np.asarray(threshold, dtype=np.float64).reshape(-1)[0]) if threshold is not None else None
    )
    return MatStruct(
        db_images=db_images,
        db_positions=_mat_positions(db_pos, len(db_images), prefer_rows, shown, "utmDb"),
        query_images=query_images,
        query_positions=_mat_positions(q_pos, len(query_images), prefer_rows, shown, "utmQ"),
        pos_dist_thr=threshold,
    )


def _mat(path: Path, part: str, images_root, every: int, allow_outside: bool) -> Iterator[Frame]:
    if part not in ("db", "query"):
        raise VprdbError(f"mat part must be 'db' or 'query' (got {part!r})")
    struct = read_mat_struct(path)
    images, positions = (
        (struct.db_images, struct.db_positions)
        if part == "db"
        else (struct.query_images, struct.query_positions)
    )
    root = str(images_root) if images_root is not None else str(path.parent)

    def entries():
        for index, (entry, (x, y)) in enumerate(zip(images, positions, strict=True)):
            finite = math.isfinite(x) and math.isfinite(y)
            yield index, entry, {"x": float(x), "y": float(y)} if finite else {"error": "position is NaN"}

    return _entry_frames(entries(), root, every, allow_outside)


# --- folders, globs, stdin, video ----------------------------------------------------------------


def _file_frame(index: int, path: str) -> Frame:
    data, error = read_file(path)
    return Frame(index=index, name=display_name(os.path.basename(path)), path=path, data=data, error=error)


def _list_images(folder: str) -> list[str]:
    try:
        with os.scandir(folder) as entries:
            names = [e.name for e in entries if is_image_name(e.name) and e.is_file()]
    except OSError as e:
        raise VprdbError(f"{display_name(folder)}: cannot list folder ({e.strerror or e})") from None
    return sorted(names, key=natural_key)


def _paths(paths: Iterable[str], every: int, start: int = 0) -> Iterator[Frame]:
    for index, path in enumerate(paths, start):
        if index % every == 0:
            yield _file_frame(index, path)


def _follow(folder: str, seen: set[str], start: int, every: int, poll_s: float, stop) -> Iterator[Frame]:
    """New image files of `folder`, each taken once its size and mtime held still across two polls."""
    pending: dict[str, tuple[int, int]] = {}
    index = start
    while True:
        try:
            if stop.wait(poll_s):
                return
        except KeyboardInterrupt:
            return
        ready = []
        for name in _list_images(folder):
            if name in seen:
                continue
            try:
                st = os.stat(os.path.join(folder, name))
            except OSError:
                pending.pop(name, None)
                continue
            signature = (st.st_size, st.st_mtime_ns)
            if pending.get(name) == signature:
                ready.append(name)
            else:
                pending[name] = signature
        for name in sorted(ready, key=natural_key):
            seen.add(name)
            del pending[name]
            if index % every == 0:
                yield _file_frame(index, os.path.join(folder, name))
            index += 1


def _folder(folder: str, every: int, follow: bool, poll_s: float, stop) -> Iterator[Frame]:
    names = _list_images(folder)
    if not names and not follow:
        exts = ", ".join(sorted(e[1:] for e in IMAGE_EXTENSIONS))
        raise VprdbError(f"{display_name(folder)}: no image files ({exts})")

    def frames():
        yield from _paths((os.path.join(folder, n) for n in names), every)
        if follow:
            yield from _follow(folder, set(names), len(names), every, poll_s, stop or threading.Event())

    return frames()


def _glob(pattern: str, every: int) -> Iterator[Frame]:
    paths = [p for p in glob.glob(pattern, recursive=True) if is_image_name(p) and os.path.isfile(p)]
    if not paths:
        raise VprdbError(f"{display_name(pattern)}: no image files match")
    return _paths(sorted(paths, key=natural_key), every)


def _stdin_paths(stream: TextIO) -> Iterator[str]:
    """Non-blank lines as paths, read as they arrive; bytes that are not UTF-8 survive (surrogateescape)."""
    binary = getattr(stream, "buffer", None)
    lines = (os.fsdecode(line) for line in binary) if binary is not None else stream
    for line in lines:
        path = line.strip()
        if path:
            yield path


def _video(path: str, every: int) -> Iterator[Frame]:
    capture = cv2.VideoCapture(path)
    if not capture.isOpened():
        capture.release()
        raise VprdbError(f"{display_name(path)}: cannot open video (corrupt, truncated or unsupported)")
    base = display_name(os.path.basename(path))

    def frames():
        try:
            index = 0
            while True:
                if index % every:
                    if not capture.grab():
                        return
                else:
                    ok, bgr = capture.read()
                    if not ok:  # the end, or the first frame that no longer decodes
                        return
                    seconds = capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                    yield Frame(
                        index=index,
                        name=f"{base}#{index:06d}",
                        path=path,
                        image=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
                        timestamp=seconds,
                    )
                index += 1
        finally:
            capture.release()

    return frames()


def _joined(frames: Iterator[Frame], table: PositionTable | None) -> Iterator[Frame]:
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
) -> Iterator[Frame]:
    """Frames of SOURCE in order; source-level problems raise VprdbError here, before any frame.

    `every=N` keeps frames 0, N, 2N, ... of the source; `positions` joins a CSV of positions by file
    name (folder, glob, stdin, video, image); `follow` keeps watching a folder until `stop` is set or
    Ctrl-C; `mat_part` picks the reference ("db") or query list of a .mat file, whose image paths are
    relative to `images_root` (default: the .mat file's folder).
    """
    if every < 1:
        raise VprdbError(f"every must be >= 1 (got {every})")
    spec = os.fspath(spec)
    suffix = os.path.splitext(spec)[1].lower()
    if positions is not None and suffix in (".csv", ".mat"):
        raise VprdbError(f"{display_name(spec)}: carries its own positions; drop --positions")
    table = PositionTable(positions) if positions is not None else None
    if follow and not os.path.isdir(spec):
        raise VprdbError(f"{display_name(spec)}: --follow needs a folder")
    if spec == "-":
        stream = stdin if stdin is not None else sys.stdin
        return _joined(_paths(_stdin_paths(stream), every), table)
    if os.path.isdir(spec):
        return _joined(_folder(spec, every, follow, poll_s, stop), table)
    if os.path.isfile(spec):
        if suffix == ".csv":
            return _manifest(Path(spec), every, allow_outside)
        if suffix == ".mat":
            return _mat(Path(spec), mat_part, images_root, every, allow_outside)
        if suffix in VIDEO_EXTENSIONS:
            return _joined(_video(spec, every), table)
        if suffix in IMAGE_EXTENSIONS:
            return _joined(_paths([spec], every), table)
        raise VprdbError(
            f"{display_name(spec)}: unsupported source (a folder, glob, video, .csv, .mat, image or '-')"
        )
    if GLOB_CHARS & set(spec):
        return _joined(_glob(spec, every), table)
    raise VprdbError(f"{display_name(spec)}: no such file or folder")
