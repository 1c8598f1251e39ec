"""Bad input at the ingest level: each case is processed, or skipped with a one-line reason; nothing
stored is lost. The decoders' own cases live in test_images.py and test_sources.py.

One manifest holds every bad file (each CLI run loads the models), a re-run with --allow-outside shows
what the first run stored is kept, and the traverse name is an SQL injection attempt that must round-trip.
"""

from __future__ import annotations

import csv
import io
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import sqlalchemy as sa
from conftest import run_cli
from datapaths import NORDLAND
from mapcheck import SMALL, create_small_map, map_problems, recompute_gap, traverse_counts
from PIL import Image
from typer.testing import CliRunner

from vprdb.cli import app
from vprdb.config import map_settings
from vprdb.images import decode_jpeg
from vprdb.store import MapStore
from vprdb.synthetic import REFERENCE, Street, StreetConfig

NASTY = "x'); DROP TABLE places; --"
W, H = SMALL.width, SMALL.height
NON_UTF8 = os.fsdecode(b"caf\xe9 au lait.jpg")  # a Latin-1 name: not UTF-8

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def jpeg(rgb: np.ndarray, quality: int = 92) -> bytes:
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    return cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


def png(array: np.ndarray) -> bytes:
    return cv2.imencode(".png", array)[1].tobytes()


def pil_bytes(image: Image.Image, fmt: str, **kw) -> bytes:
    out = io.BytesIO()
    image.save(out, fmt, **kw)
    return out.getvalue()


def nordland_or_tiny(frame: np.ndarray) -> bytes:
    """A real 64x32 Nordland frame when the real data is present, else one made here."""
    folder = NORDLAND / "reference"
    files = sorted(folder.glob("*.png")) if folder.is_dir() else []
    return files[0].read_bytes() if files else png(cv2.resize(frame, (64, 32), interpolation=cv2.INTER_AREA))


def rotated_by_exif(frame: np.ndarray) -> bytes:
    """The frame stored turned a quarter left, with EXIF orientation 6 ("turn right to view")."""
    exif = Image.Exif()
    exif[0x0112] = 6
    return pil_bytes(
        Image.fromarray(np.ascontiguousarray(np.rot90(frame, 1))), "JPEG", quality=92, exif=exif.tobytes()
    )


# name in the manifest -> what the run must do with it: "stored", "duplicate", or part of the reason
EXPECTED = {
    "frame_0.jpg": "stored",
    "frame_1.jpg": "stored",
    "frame_2.jpg": "stored",
    "street corner 3.jpg": "stored",
    NON_UTF8: "stored",
    "deep16.png": "stored",
    "gray.jpg": "stored",
    "rgba.png": "stored",
    "cmyk.jpg": "stored",
    "rotated.jpg": "stored",
    "nordland.png": "stored",
    "huge.jpg": "stored",
    "extra_fields.jpg": "stored",
    "copy_of_frame_0.jpg": "duplicate",
    "truncated.jpg": "truncated JPEG",
    "empty.jpg": "empty file",
    "notes.jpg": "not an image (looks like text)",
    "missing.jpg": "file not found",
    "no_x.jpg": "position",
    "nan_x.jpg": "position",  # the manifest's reason would be more precise
    "../outside.jpg": "outside the manifest folder",
}


def write_bad_traverse(root: Path) -> Path:
    frames = [
        Street(StreetConfig(seed=4, num_frames=16, width=W, height=H)).render(i, REFERENCE) for i in range(16)
    ]
    files = {
        "frame_0.jpg": jpeg(frames[0]),
        "frame_1.jpg": jpeg(frames[1]),
        "frame_2.jpg": jpeg(frames[2]),
        "street corner 3.jpg": jpeg(frames[3]),
        NON_UTF8: jpeg(frames[4]),
        "deep16.png": png(cv2.cvtColor(frames[5], cv2.COLOR_RGB2BGR).astype(np.uint16) * 257),
        "gray.jpg": cv2.imencode(".jpg", cv2.cvtColor(frames[6], cv2.COLOR_RGB2GRAY))[1].tobytes(),
        "rgba.png": png(
            np.dstack([cv2.cvtColor(frames[7], cv2.COLOR_RGB2BGR), np.full((H, W), 200, np.uint8)])
        ),
        "cmyk.jpg": pil_bytes(Image.fromarray(frames[8]).convert("CMYK"), "JPEG", quality=92),
        "rotated.jpg": rotated_by_exif(frames[9]),
        "nordland.png": nordland_or_tiny(frames[10]),
        "huge.jpg": jpeg(cv2.resize(frames[11], (8000, 6000), interpolation=cv2.INTER_LINEAR), 80),
        "extra_fields.jpg": jpeg(frames[12]),
        "copy_of_frame_0.jpg": jpeg(frames[0]),
        "truncated.jpg": jpeg(frames[13])[:3000],
        "empty.jpg": b"",
        "notes.jpg": b"shopping list\n" * 40,
        "no_x.jpg": jpeg(frames[14]),
        "nan_x.jpg": jpeg(frames[15]),
    }
    folder = root / "traverse"
    folder.mkdir()
    for name, data in files.items():
        (folder / name).write_bytes(data)
    (root / "outside.jpg").write_bytes(jpeg(np.ascontiguousarray(frames[1][::-1])))
    rows = io.StringIO()
    writer = csv.writer(rows)
    writer.writerow(["path", "x", "y", "note"])
    for i, name in enumerate(EXPECTED):
        x = "" if name == "no_x.jpg" else "nan" if name == "nan_x.jpg" else f"{1.5 * i:.1f}"
        extra = ["more", "fields", "than", "the header"] if name == "extra_fields.jpg" else []
        writer.writerow([name, x, "0.0", "team A", *extra])
    (folder / "manifest.csv").write_bytes(rows.getvalue().encode("utf-8", "surrogateescape"))
    return folder / "manifest.csv"


def stored_paths(target: str) -> dict[str, int]:
    """Stored place ids by file name (as the map shows it)."""
    with MapStore.open(target, readonly=True) as store:
        return {
            os.path.basename(store.place(int(i)).original_path): int(i)
            for i in store.utility_rows().place_ids
        }


def test_one_manifest_of_bad_input_stores_the_good_frames_and_skips_the_rest_in_one_line_each(
    tmp_path, monkeypatch
):
    monkeypatch.setenv("COLUMNS", "400")  # rich wraps long lines at 80 columns off a terminal
    manifest = write_bad_traverse(tmp_path)
    target = str(tmp_path / "city.vprdb")
    MapStore.create(target, map_settings(**{**SMALL.__dict__, "position_kind": "metres"})).close()
    first = run_cli("ingest", target, str(manifest), "--traverse", NASTY, "--batch-size", "4")

    stored = [n for n, outcome in EXPECTED.items() if outcome == "stored"]
    bad = {n: why for n, why in EXPECTED.items() if why not in ("stored", "duplicate")}
    assert f"ingested {len(stored)}, skipped {len(bad)}, duplicates 1" in first.stderr
    skipped = [line for line in first.stderr.splitlines() if line.startswith("skipped ")]
    assert len(skipped) == len(bad)
    for name, why in bad.items():
        shown = os.fsencode(name).decode("utf-8", "backslashreplace")
        assert any(line.startswith(f"skipped {shown}: ") and why in line for line in skipped), (name, skipped)
    assert "Traceback" not in first.stderr

    names = stored_paths(target)
    assert set(names) == {os.fsencode(n).decode("utf-8", "backslashreplace") for n in stored}
    assert "caf\\xe9 au lait.jpg" in names  # the undecodable byte is kept, printable
    assert traverse_counts(target) == {NASTY: len(stored)}  # bound parameters: the name round-trips
    with MapStore.open(target, readonly=True) as store:
        upright = Street(StreetConfig(seed=4, num_frames=16, width=W, height=H)).render(9, REFERENCE)
        got = decode_jpeg(store.place_image(names["rotated.jpg"])).astype(int)
        assert np.abs(got - upright).mean() < 12  # EXIF orientation applied before storing
        for name in ("huge.jpg", "nordland.png", "deep16.png"):
            assert decode_jpeg(store.place_image(names[name])).shape == (H, W, 3)
    assert map_problems(target) == [] and recompute_gap(target) < 1e-9

    again = run_cli("ingest", target, str(manifest), "--traverse", NASTY, "--allow-outside")
    assert f"ingested 1, skipped {len(bad) - 1}, duplicates {len(stored) + 1}" in again.stderr
    after = stored_paths(target)
    assert {k: after[k] for k in names} == names and "outside.jpg" in after  # nothing stored is lost
    assert map_problems(target) == [] and recompute_gap(target) < 1e-9


def test_a_video_that_ends_early_stores_the_frames_before_the_cut(tmp_path):
    street = Street(StreetConfig(seed=4, num_frames=12, width=W, height=H))
    writer = cv2.VideoWriter(str(tmp_path / "full.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 5, (W, H))
    for i in range(12):
        writer.write(cv2.cvtColor(street.render(i, REFERENCE), cv2.COLOR_RGB2BGR))
    writer.release()
    data = (tmp_path / "full.avi").read_bytes()
    (tmp_path / "cut.avi").write_bytes(data[: len(data) // 2])
    target = create_small_map(str(tmp_path / "video.vprdb"))
    proc = run_cli("ingest", target, str(tmp_path / "cut.avi"), "--traverse", "dashcam", "--frame-positions")
    count = traverse_counts(target)["dashcam"]
    assert 3 <= count < 12 and f"ingested {count}, skipped 0, duplicates 0" in proc.stderr
    assert map_problems(target) == [] and recompute_gap(target) < 1e-9


@pytest.mark.parametrize("kind", ["text", "other-database", "newer-schema"])
def test_ingest_into_what_is_not_a_map_of_this_vprdb_is_one_line_and_changes_nothing(tmp_path, kind):
    path = tmp_path / "city.vprdb"
    if kind == "text":
        path.write_text("not a map\n" * 100)
        want = f"error: {path} is not a vprdb map"
    elif kind == "other-database":
        engine = sa.create_engine(f"duckdb:///{path}")
        with engine.begin() as conn:
            conn.execute(sa.text("CREATE TABLE sales (id INTEGER)"))
        engine.dispose()
        want = f"error: {path} is not a vprdb map"
    else:
        create_small_map(str(path))
        engine = sa.create_engine(f"duckdb:///{path}")
        with engine.begin() as conn:
            conn.execute(sa.text("UPDATE alembic_version SET version_num = '0099'"))
        engine.dispose()
        want = f"error: {path} is at schema revision 0099, made by a newer vprdb: upgrade vprdb"
    before = path.read_bytes()
    frames = tmp_path / "frames"
    frames.mkdir()
    shutil.copy(Path(__file__), frames / "x.jpg")
    args = ["ingest", str(path), str(frames), "--traverse", "t", "--frame-positions"]
    result = CliRunner().invoke(app, args, env={"COLUMNS": "400"})
    assert result.exit_code == 1
    assert result.stderr.strip() == want
    assert path.read_bytes() == before
