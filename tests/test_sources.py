"""Frame sources on real files, folders, videos, manifests, .mat files and pipes the tests write."""

from __future__ import annotations

import io
import os
import threading
import time

import cv2
import numpy as np
import pytest
from datapaths import NORDLAND
from framefiles import image, jpeg, names, write

from vprdb.errors import BadFrameError, VprdbError
from vprdb.images import decode_image
from vprdb.sources import OUTSIDE, display_name, natural_key, open_source

# --- folders and globs -----------------------------------------------------------------------------


def test_a_folder_is_read_in_natural_order_skipping_hidden_and_other_files(tmp_path):
    for name in [
        "Image10.jpg",
        "Image2.JPG",
        "image1.png",
        "Image2b.jpeg",
        ".hidden.jpg",
        "notes.txt",
        "a.tiff",
    ]:
        write(tmp_path / name)
    (tmp_path / "sub.jpg").mkdir()  # a folder with an image's name is not a file
    frames = list(open_source(tmp_path))
    assert names(frames) == ["a.tiff", "image1.png", "Image2.JPG", "Image2b.jpeg", "Image10.jpg"]
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    assert all(f.error is None and f.data == (tmp_path / f.name).read_bytes() for f in frames)


def test_natural_key_compares_digit_runs_as_numbers():
    assert sorted(["f10", "f9", "F1", "f100", "f09"], key=natural_key) == ["F1", "f09", "f9", "f10", "f100"]


def test_every_n_keeps_every_nth_frame_with_its_source_index(tmp_path):
    for i in range(10):
        write(tmp_path / f"frame{i}.jpg", seed=i)
    frames = list(open_source(tmp_path, every=3))
    assert [f.index for f in frames] == [0, 3, 6, 9]
    assert names(frames) == ["frame0.jpg", "frame3.jpg", "frame6.jpg", "frame9.jpg"]


def test_a_glob_selects_images_in_natural_order(tmp_path):
    for name in ["cam_a/x2.jpg", "cam_a/x10.jpg", "cam_b/x1.jpg", "cam_a/x3.txt"]:
        write(tmp_path / name)
    frames = list(open_source(str(tmp_path / "cam_a" / "x*")))
    assert names(frames) == ["x2.jpg", "x10.jpg"]
    frames = list(open_source(str(tmp_path / "**" / "*.jpg")))
    assert names(frames) == ["x2.jpg", "x10.jpg", "x1.jpg"]


def test_source_level_problems_are_one_line_errors_naming_the_source(tmp_path):
    (tmp_path / "empty").mkdir()
    write(tmp_path / "doc.pdf", b"%PDF")
    cases = {
        str(tmp_path / "empty"): "no image files",
        str(tmp_path / "missing"): "no such file or folder",
        str(tmp_path / "*.png"): "no image files match",
        str(tmp_path / "doc.pdf"): "unsupported source",
    }
    for spec, reason in cases.items():
        with pytest.raises(VprdbError) as err:
            open_source(spec)
        message = str(err.value)
        assert "\n" not in message and message.startswith(spec) and reason in message
    with pytest.raises(VprdbError, match="every must be >= 1"):
        open_source(tmp_path, every=0)


def test_non_utf8_and_space_containing_file_names_are_read_and_shown_safely(tmp_path):
    raw = os.fsencode(tmp_path) + b"/caf\xe9 night 1.jpg"
    data = jpeg(3)
    with open(raw, "wb") as f:
        f.write(data)
    write(tmp_path / "with space 2.jpg")
    frames = list(open_source(tmp_path))
    assert names(frames) == ["caf\\xe9 night 1.jpg", "with space 2.jpg"]
    assert frames[0].data == data and os.fsencode(frames[0].path) == raw
    assert frames[0].name.encode("utf-8")  # printable, JSON-safe
    assert display_name(os.fsdecode(b"\xff\xfe.png")) == "\\xff\\xfe.png"


def test_bad_files_in_a_folder_each_give_one_line_naming_the_file(tmp_path):
    good = jpeg(1)
    write(tmp_path / "01 good.jpg", good)
    write(tmp_path / "02 truncated.jpg", good[: len(good) // 2])
    write(tmp_path / "03 empty.jpg", b"")
    write(tmp_path / "04 text.jpg", b"this is not a picture\n")
    write(tmp_path / "05 deep.png", cv2.imencode(".png", (image(2).astype(np.uint16) * 257))[1].tobytes())
    write(tmp_path / "06 grey.png", cv2.imencode(".png", image(3)[..., 0])[1].tobytes())
    rgba = np.dstack([image(4), np.full((48, 64), 128, np.uint8)])
    write(tmp_path / "07 rgba.png", cv2.imencode(".png", rgba)[1].tobytes())
    outcome = {}
    for frame in open_source(tmp_path):
        assert frame.error is None
        try:
            outcome[frame.name] = decode_image(frame.data, frame.name).shape
        except BadFrameError as e:
            outcome[frame.name] = str(e)
    assert outcome == {
        "01 good.jpg": (48, 64, 3),
        "02 truncated.jpg": "02 truncated.jpg: truncated JPEG (no end-of-image marker)",
        "03 empty.jpg": "03 empty.jpg: empty file",
        "04 text.jpg": "04 text.jpg: not an image (looks like text)",
        "05 deep.png": (48, 64, 3),
        "06 grey.png": (48, 64, 3),
        "07 rgba.png": (48, 64, 3),
    }


def test_an_unreadable_file_is_a_frame_error_not_a_crash(tmp_path):
    path = write(tmp_path / "locked.jpg")
    path.chmod(0)
    try:
        if os.access(path, os.R_OK):
            pytest.skip("running as a user that can read mode-000 files (root)")
        (frame,) = open_source(tmp_path)
        assert frame.data is None and frame.error == "permission denied"
    finally:
        path.chmod(0o644)


@pytest.mark.realdata
def test_the_nordland_reference_folder_reads_in_order():
    folder = NORDLAND / "reference"
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent")
    frames = list(open_source(folder, every=100))
    assert len(frames) == 10 and frames[1].index == 100
    assert decode_image(frames[1].data, frames[1].name).shape == (32, 64, 3)


# --- positions and manifests -----------------------------------------------------------------------


def test_a_positions_file_joins_positions_by_file_name(tmp_path):
    for name in ["a.jpg", "b.jpg", "c.jpg", "d.jpg"]:
        write(tmp_path / "imgs" / name)
    (tmp_path / "pos.csv").write_text(
        "name,x,y,timestamp,comment\n"
        "a.jpg,1.5,2.5,10,first\n"
        "sub/b.jpg,3,4,2024-05-01T12:00:00Z,matched by file name\n"
        "c.jpg,nan,4,,\n"
    )
    frames = {f.name: f for f in open_source(tmp_path / "imgs", positions=tmp_path / "pos.csv")}
    assert (frames["a.jpg"].x, frames["a.jpg"].y, frames["a.jpg"].timestamp) == (1.5, 2.5, 10.0)
    assert frames["b.jpg"].timestamp == 1714564800.0 and frames["b.jpg"].error is None
    assert frames["c.jpg"].error == "position x is nan"
    assert frames["d.jpg"].error == "no position in pos.csv"


def test_a_positions_file_needs_a_name_and_position_columns(tmp_path):
    write(tmp_path / "imgs" / "a.jpg")
    (tmp_path / "nopos.csv").write_text("name,comment\na.jpg,x\n")
    (tmp_path / "half.csv").write_text("name,lat\na.jpg,1\n")
    (tmp_path / "dup.csv").write_text("name,x,y\na.jpg,1,2\na.jpg,3,4\n")
    with pytest.raises(VprdbError, match=r"nopos\.csv: no position columns"):
        open_source(tmp_path / "imgs", positions=tmp_path / "nopos.csv")
    with pytest.raises(VprdbError, match=r"half\.csv: column 'lat' without 'lon'$"):
        open_source(tmp_path / "imgs", positions=tmp_path / "half.csv")
    with pytest.raises(VprdbError, match=r"dup\.csv: line 3: a\.jpg is listed twice"):
        open_source(tmp_path / "imgs", positions=tmp_path / "dup.csv")


def test_a_manifest_gives_paths_positions_and_per_frame_errors(tmp_path):
    root = tmp_path / "survey"
    for name in ["img/1.jpg", "img/2.jpg", "img/3.jpg", "img/4.jpg", "img/6 x.jpg"]:
        write(root / name)
    write(tmp_path / "secret.jpg")
    (root / "link.jpg").symlink_to(tmp_path / "secret.jpg")
    (root / "m.csv").write_text(
        "Path,Latitude,Longitude,timestamp,operator\n"
        "img/1.jpg,52.5,13.4,1.0,ann\n"
        "img/2.jpg,,13.4,2.0,ann\n"  # missing latitude
        "img/3.jpg,NaN,13.4,3.0,ann\n"
        "img/4.jpg,52.5\n"  # short row: no longitude
        "img/5.jpg,52.5,13.4,5.0,ann\n"  # file does not exist
        "\n"
        "img/6 x.jpg,52.6,13.5,6.0,ann,extra,columns\n"
        "../secret.jpg,52.5,13.4,7.0,ann\n"
        "link.jpg,52.5,13.4,8.0,ann\n"
        f"{tmp_path / 'secret.jpg'},52.5,13.4,9.0,ann\n"
        "img/1.jpg,95,13.4,10.0,ann\n"
        "img,52.5,13.4,11.0,ann\n"
    )
    frames = list(open_source(root / "m.csv"))
    assert [f.index for f in frames] == list(range(11))
    errors = [f.error for f in frames]
    assert errors == [
        None,
        "missing position (lat is empty)",
        "position lat is NaN",
        "missing position (lon is empty)",
        "file not found",
        None,
        OUTSIDE,
        OUTSIDE,
        OUTSIDE,
        "lat/lon out of range (95.0, 13.4)",
        "is a folder, not an image file",
    ]
    first, sixth = frames[0], frames[5]
    assert (first.lat, first.lon, first.timestamp, first.x) == (52.5, 13.4, 1.0, None)
    assert first.name == "img/1.jpg" and first.data == (root / "img/1.jpg").read_bytes()
    assert (sixth.name, sixth.lat) == ("img/6 x.jpg", 52.6)
    assert all(f.data is None for f in frames if f.error)
    inside = list(open_source(root / "m.csv", allow_outside=True))
    assert [f.error for f in inside[6:9]] == [None, None, None]
    assert inside[6].data == (tmp_path / "secret.jpg").read_bytes()


def test_a_manifest_with_xy_and_every_n(tmp_path):
    for i in range(6):
        write(tmp_path / f"{i}.png", cv2.imencode(".png", image(i))[1].tobytes())
    rows = "".join(f"{i}.png,{i * 10.0},{-i * 1.0}\n" for i in range(6))
    (tmp_path / "m.csv").write_text("path,x,y\n" + rows)
    frames = list(open_source(tmp_path / "m.csv", every=2))
    assert [(f.index, f.x, f.y) for f in frames] == [(0, 0.0, -0.0), (2, 20.0, -2.0), (4, 40.0, -4.0)]


def test_a_manifest_without_positions_gives_frames_without_them(tmp_path):
    write(tmp_path / "a.jpg")
    (tmp_path / "m.csv").write_text("\ufeffpath\na.jpg\n")  # a BOM, as spreadsheets write it
    (frame,) = open_source(tmp_path / "m.csv")
    assert frame.error is None and (frame.x, frame.lat) == (None, None)


def test_a_broken_manifest_is_one_line_naming_the_file(tmp_path):
    (tmp_path / "nopath.csv").write_text("file,x,y\na.jpg,1,2\n")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(VprdbError) as err:
        open_source(tmp_path / "nopath.csv")
    assert str(err.value) == f"{tmp_path / 'nopath.csv'}: no 'path' column (columns: file, x, y)"
    with pytest.raises(VprdbError, match=r"empty\.csv: empty CSV file"):
        open_source(tmp_path / "empty.csv")
    with pytest.raises(VprdbError, match="carries its own positions"):
        open_source(tmp_path / "nopath.csv", positions=tmp_path / "nopath.csv")


# --- stdin -----------------------------------------------------------------------------------------


def test_stdin_reads_one_path_per_line_ignoring_blank_lines(tmp_path):
    a, b = write(tmp_path / "a.jpg"), write(tmp_path / "b c.jpg", seed=1)
    stream = io.StringIO(f"{a}\n\n   \n{b}\r\n{tmp_path / 'gone.jpg'}\n")
    frames = list(open_source("-", stdin=stream))
    assert names(frames) == ["a.jpg", "b c.jpg", "gone.jpg"]
    assert [f.index for f in frames] == [0, 1, 2]
    assert frames[1].data == b.read_bytes() and frames[2].error == "file not found"


def test_stdin_paths_are_taken_as_they_arrive_through_a_pipe(tmp_path):
    a, b = write(tmp_path / "a.jpg"), write(tmp_path / "caf\xe9.jpg", seed=1)
    read_fd, write_fd = os.pipe()
    with os.fdopen(read_fd, "r") as reader, os.fdopen(write_fd, "wb", buffering=0) as writer:
        frames = open_source("-", stdin=reader)
        writer.write(os.fsencode(a) + b"\n")
        first = next(frames)  # the writer is still open: a line is enough
        assert first.name == "a.jpg" and first.error is None
        writer.write(os.fsencode(b) + b"\n")
        writer.close()
        rest = list(frames)
    assert [f.name for f in rest] == ["caf\xe9.jpg"] and rest[0].data == b.read_bytes()


# --- a watched folder ------------------------------------------------------------------------------


def test_a_watched_folder_yields_existing_files_then_new_ones_until_stopped(tmp_path):
    write(tmp_path / "old2.jpg")
    write(tmp_path / "old10.jpg")
    stop = threading.Event()
    new = jpeg(7)

    def arrive():
        time.sleep(0.3)
        write(tmp_path / ".incoming.jpg", new)  # hidden while it is written
        os.rename(tmp_path / ".incoming.jpg", tmp_path / "new1.jpg")
        write(tmp_path / "note.txt", b"ignored")

    writer = threading.Thread(target=arrive)
    writer.start()
    seen = []
    started = time.perf_counter()
    for frame in open_source(tmp_path, follow=True, poll_s=0.05, stop=stop):
        seen.append(frame)
        if frame.name == "new1.jpg":
            stop.set()
        assert time.perf_counter() - started < 10, "the new file never arrived"
    writer.join()
    assert names(seen) == ["old2.jpg", "old10.jpg", "new1.jpg"]
    assert [f.index for f in seen] == [0, 1, 2]
    assert seen[2].data == new


class PollClock:
    """A stop event whose every wait is one poll: it runs the next writer step instead of sleeping."""

    def __init__(self, steps):
        self.steps = list(steps)
        self.polls = 0

    def wait(self, timeout):
        self.polls += 1
        if self.steps:
            self.steps.pop(0)()
        return self.polls > 50


def test_a_watched_folder_waits_until_a_growing_file_stops_growing(tmp_path):
    data = jpeg(8)
    path = tmp_path / "slow.jpg"
    chunks = [data[i : i + 300] for i in range(0, len(data), 300)]
    assert len(chunks) >= 3

    def append(chunk):
        return lambda: path.open("ab").write(chunk)

    clock = PollClock(append(c) for c in chunks)
    frames = open_source(tmp_path, follow=True, stop=clock)
    frame = next(frames)
    assert frame.data == data  # never taken while it still grew between two polls
    assert clock.polls == len(chunks) + 1
    assert list(frames) == []


def test_a_watched_folder_may_start_empty_and_ctrl_c_ends_it_cleanly(tmp_path):
    class CtrlC:
        def wait(self, timeout):
            raise KeyboardInterrupt

    assert list(open_source(tmp_path, follow=True, stop=CtrlC())) == []
    write(tmp_path / "a.jpg")
    with pytest.raises(VprdbError, match="--follow needs a folder"):
        open_source(tmp_path / "a.jpg", follow=True)
