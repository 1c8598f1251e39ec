"""HEAPUtil / pytorch-NetVlad `.mat` dbStruct files: their image lists and positions, and their frames."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import VprdbError
from .frame import Frame, display_name, entry_frames


@dataclass(frozen=True)
class MatStruct:
    """The image lists and positions of a HEAPUtil / pytorch-NetVlad dbStruct file."""

    db_images: list[str]
    db_positions: np.ndarray  # (numDb, 2) metres (UTM easting, northing)
    query_images: list[str]
    query_positions: np.ndarray  # (numQ, 2)
    pos_dist_thr: float | None  # the dataset's positive radius in metres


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


def mat_frames(path: Path, part: str, images_root, every: int, allow_outside: bool) -> Iterator[Frame]:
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

    return entry_frames(entries(), root, every, allow_outside)
