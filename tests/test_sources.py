"""Frame sources on real files, folders, videos, manifests, .mat files and pipes the tests write."""

from __future__ import annotations

import io
import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
from datapaths import NORDLAND

from vprdb.errors import BadFrameError, VprdbError
from vprdb.evaluate import load_ground_truth
from vprdb.images import decode_image
from vprdb.sources import OUTSIDE, display_name, natural_key, open_source, read_mat_struct


def image(seed: int = 0, h: int = 48, w: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)


def jpeg(seed: int = 0) -> bytes:
    return cv2.imencode(".jpg", image(seed))[1].tobytes()


def write(path: Path, data: bytes | None = None, seed: int = 0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(jpeg(seed) if data is None else data)
    return path


def names(frames) -> list[str]:
    return [f.name for f in frames]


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


# --- HEAPUtil / pytorch-NetVlad .mat ---------------------------------------------------------------


def heaputil_mat(path: Path, db: list[str], loc_db, q: list[str], loc_q, thr: float = 25.0) -> None:
    """The layout of HEAPUtil's dataset-mat-files: a 1 x 8 cell array read as mat['dbStruct'][0]."""
    cells = [np.array(db), np.asarray(loc_db, float), np.array(q), np.asarray(loc_q, float)]
    cells += [len(db), len(q), thr, thr * thr]
    scipy.io.savemat(path, {"dbStruct": np.array(cells, dtype=object)})


def test_a_heaputil_mat_file_gives_reference_and_query_frames_with_utm_positions(tmp_path):
    db = ["ref/img 1.jpg", "ref/image10.jpg", "ref/img2.jpg"]  # kept in the file's order
    for i, name in enumerate(db + ["qry/q1.jpg"]):
        write(tmp_path / name, seed=i)
    loc_db = [[500000.0, 5800000.0], [500010.0, 5800000.0], [np.nan, 5800020.0]]
    heaputil_mat(tmp_path / "city.mat", db, loc_db, ["qry/q1.jpg"], [[500001.0, 5800001.0]])
    raw = scipy.io.loadmat(tmp_path / "city.mat")["dbStruct"][0]
    assert raw[0][0].endswith("  ")  # char matrix rows are padded with spaces, as HEAPUtil strips
    struct = read_mat_struct(tmp_path / "city.mat")
    assert struct.db_images == db and struct.pos_dist_thr == 25.0
    assert struct.db_positions.shape == (3, 2) and struct.query_positions.shape == (1, 2)
    frames = list(open_source(tmp_path / "city.mat"))
    assert names(frames) == db
    assert (frames[0].x, frames[0].y) == (500000.0, 5800000.0)
    assert frames[0].data == (tmp_path / "ref/img 1.jpg").read_bytes()
    assert frames[2].error == "position is NaN"
    (query,) = open_source(tmp_path / "city.mat", mat_part="query")
    assert (query.name, query.x, query.y, query.error) == ("qry/q1.jpg", 500001.0, 5800001.0, None)


def test_a_heaputil_mat_file_is_a_ground_truth_of_metric_query_positions(tmp_path):
    write(tmp_path / "qry/q1.jpg")
    heaputil_mat(tmp_path / "city.mat", ["ref/a.jpg"], [[0.0, 0.0]], ["qry/q1.jpg"], [[500001.0, 5800001.0]])
    truth = load_ground_truth(tmp_path / "city.mat")
    assert truth.kind == "metric"
    assert np.array_equal(truth.target("q1.jpg"), [500001.0, 5800001.0])


def cell_array(items: list[str]) -> np.ndarray:
    """An N x 1 MATLAB cell array of strings, as pytorch-NetVlad's dbImage."""
    return np.array(items, dtype=object).reshape(-1, 1)


def test_a_netvlad_struct_mat_file_with_2xn_positions_and_an_images_root(tmp_path):
    images = tmp_path / "images"
    for i, name in enumerate(["db/a.jpg", "db/b.jpg", "q/c.jpg"]):
        write(images / name, seed=i)
    (tmp_path / "meta").mkdir()
    mat = tmp_path / "meta" / "pitts_val.mat"
    scipy.io.savemat(
        mat,
        {
            "dbStruct": {
                "whichSet": "val",
                "dbImage": cell_array(["db/a.jpg", "db/b.jpg"]),
                "utmDb": np.array([[1.0, 2.0], [10.0, 20.0]]),  # 2 x N: eastings, then northings
                "qImage": cell_array(["q/c.jpg"]),
                "utmQ": np.array([[1.5], [15.0]]),
                "numDb": 2,
                "numQ": 1,
                "posDistThr": 25,
                "posDistSqThr": 625,
                "nonTrivPosDistSqThr": 100,
            }
        },
    )
    frames = list(open_source(mat, images_root=images))
    assert [(f.name, f.x, f.y, f.error) for f in frames] == [
        ("db/a.jpg", 1.0, 10.0, None),
        ("db/b.jpg", 2.0, 20.0, None),
    ]
    (query,) = open_source(mat, mat_part="query", images_root=images)
    assert (query.x, query.y, query.data) == (1.5, 15.0, (images / "q/c.jpg").read_bytes())
    (outside,) = open_source(mat, mat_part="query")  # root = the .mat's folder: image not found there
    assert outside.error == "file not found"


def test_a_broken_mat_file_is_one_line_naming_the_file(tmp_path):
    write(tmp_path / "fake.mat", b"MATLAB? no, just text\n" * 20)
    scipy.io.savemat(tmp_path / "other.mat", {"foo": np.zeros(3)})
    heaputil_mat(tmp_path / "bad.mat", ["a.jpg", "b.jpg"], [[1.0, 2.0, 3.0]], ["c.jpg"], [[0.0, 0.0]])
    for name, reason in [
        ("fake.mat", "not a readable MATLAB .mat file"),
        ("other.mat", "no dbStruct variable (variables: foo)"),
        ("bad.mat", "utmDb has shape (1, 3), expected (2, 2) for 2 images"),
    ]:
        with pytest.raises(VprdbError) as err:
            open_source(tmp_path / name)
        assert str(err.value).startswith(f"{tmp_path / name}: ") and reason in str(err.value)
        assert "\n" not in str(err.value)
    with pytest.raises(VprdbError, match="mat part must be 'db' or 'query'"):
        open_source(tmp_path / "bad.mat", mat_part="train")


# --- video -----------------------------------------------------------------------------------------


def write_video(path: Path, fourcc: str, count: int = 40) -> list[np.ndarray]:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10, (64, 48))
    assert writer.isOpened()
    frames = [cv2.resize(image(i), (64, 48)) for i in range(count)]
    for f in frames:
        writer.write(f)
    writer.release()
    return frames


@pytest.mark.parametrize(("suffix", "fourcc"), [(".avi", "MJPG"), (".mp4", "mp4v")])
def test_a_video_gives_every_nth_frame_as_rgb(tmp_path, suffix, fourcc):
    written = write_video(tmp_path / f"clip{suffix}", fourcc)
    frames = list(open_source(tmp_path / f"clip{suffix}", every=10))
    assert [f.index for f in frames] == [0, 10, 20, 30]
    assert frames[1].name == f"clip{suffix}#000010"
    assert frames[1].data is None and frames[1].image.shape == (48, 64, 3)
    expected = cv2.cvtColor(written[10], cv2.COLOR_BGR2RGB).astype(int)
    assert np.abs(frames[1].image.astype(int) - expected).mean() < 25
    assert frames[1].timestamp == pytest.approx(1.0, abs=0.11)


def test_a_video_truncated_halfway_ends_with_the_frames_it_decoded(tmp_path):
    write_video(tmp_path / "full.avi", "MJPG")
    data = (tmp_path / "full.avi").read_bytes()
    write(tmp_path / "cut.avi", data[: len(data) // 2])
    frames = list(open_source(tmp_path / "cut.avi"))
    assert 10 <= len(frames) < 40
    assert [f.index for f in frames] == list(range(len(frames)))


def test_a_video_that_cannot_be_opened_is_one_line_naming_it(tmp_path):
    write_video(tmp_path / "full.mp4", "mp4v")
    data = (tmp_path / "full.mp4").read_bytes()
    write(tmp_path / "cut.mp4", data[: len(data) // 2])  # the index (moov) is at the end: nothing left
    write(tmp_path / "junk.mkv", b"not a video at all")
    for name in ["cut.mp4", "junk.mkv"]:
        with pytest.raises(VprdbError) as err:
            open_source(tmp_path / name)
        assert str(err.value) == f"{tmp_path / name}: cannot open video (corrupt, truncated or unsupported)"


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
