"""CSV tables: manifests (a path column, optional positions and timestamps) and `--positions` files."""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Iterator
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

from ..errors import VprdbError
from .frame import Frame, display_name, entry_frames

_ALIASES = {"latitude": "lat", "longitude": "lon", "lng": "lon", "easting": "x", "northing": "y"}
_PAIRS = (("x", "y"), ("lat", "lon"))


def read_table(path: Path) -> tuple[list[str], list[tuple[int, dict[str, str]]]]:
    """Header (lower-case, aliases folded) and the non-blank rows with their first line numbers.

    A quote left open would swallow the rows after it into one field: a field that runs over a line
    break, or a quote never closed, refuses the file, naming the line.
    """
    shown = display_name(str(path))
    try:
        text = path.read_bytes().decode("utf-8-sig", "surrogateescape")
    except OSError as e:
        raise VprdbError(f"{shown}: cannot read ({e.strerror or e})") from None
    reader = csv.reader(io.StringIO(text), strict=True)
    start = 1
    try:
        header = next(reader, None)
        if not header:
            raise VprdbError(f"{shown}: empty CSV file (a header line is needed)")
        _one_line(shown, header, start, reader.line_num)
        header = [_ALIASES.get(h.strip().casefold(), h.strip().casefold()) for h in header]
        rows = []
        start = reader.line_num + 1
        for r in reader:
            _one_line(shown, r, start, reader.line_num)
            if any(c.strip() for c in r):
                rows.append((start, dict(zip(header, r, strict=False))))
            start = reader.line_num + 1
    except csv.Error as e:
        if "unexpected end of data" in str(e):
            raise VprdbError(f"{shown}: line {start}: a quote is opened and never closed") from None
        raise VprdbError(f"{shown}: line {reader.line_num}: not readable as CSV ({e})") from None
    for a, b in _PAIRS:
        if (a in header) != (b in header):
            have, missing = (a, b) if a in header else (b, a)
            raise VprdbError(f"{shown}: column '{have}' without '{missing}'")
    return header, rows


def _one_line(shown: str, row: list[str], start: int, end: int) -> None:
    if any("\n" in c or "\r" in c for c in row):
        raise VprdbError(f"{shown}: line {start}: a quoted field runs on to line {end} (a quote left open?)")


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


def manifest_frames(path: Path, every: int, allow_outside: bool) -> Iterator[Frame]:
    header, rows = read_table(path)
    if "path" not in header:
        raise VprdbError(f"{display_name(str(path))}: no 'path' column (columns: {', '.join(header)})")

    def entries():
        for index, (_, row) in enumerate(rows):
            entry = (row.get("path") or "").strip()
            try:
                yield index, entry, _row_fields(row, header)
            except ValueError as e:
                yield index, entry, {"error": str(e)}

    return entry_frames(entries(), str(path.parent), every, allow_outside)


class PositionTable:
    """A `--positions` CSV: positions joined to frames by file name."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.shown = display_name(str(self.path))
        self.header, rows = read_table(self.path)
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
