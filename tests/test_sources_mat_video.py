"""Frame sources from HEAPUtil / pytorch-NetVlad .mat files and from videos the tests write."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
from framefiles import image, names, write

from vprdb.errors import VprdbError
from vprdb.evaluate import load_ground_truth
from vprdb.sources import open_source, read_mat_struct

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


def test_a_video_whose_name_is_not_utf8_is_one_line_not_a_crash(tmp_path):
    write_video(tmp_path / "clip.avi", "MJPG", count=3)
    odd = os.fsdecode(os.path.join(os.fsencode(tmp_path), b"caf\xe9.avi"))  # a Latin-1 file name
    os.rename(tmp_path / "clip.avi", odd)
    with pytest.raises(VprdbError) as err:  # OpenCV given this name crashed the process
        open_source(odd)
    reason = "the name is not UTF-8, which OpenCV cannot open (rename it)"
    assert str(err.value) == f"{tmp_path}/caf\\xe9.avi: {reason}"


def test_a_video_that_cannot_be_opened_is_one_line_naming_it(tmp_path):
    write_video(tmp_path / "full.mp4", "mp4v")
    data = (tmp_path / "full.mp4").read_bytes()
    write(tmp_path / "cut.mp4", data[: len(data) // 2])  # the index (moov) is at the end: nothing left
    write(tmp_path / "junk.mkv", b"not a video at all")
    for name in ["cut.mp4", "junk.mkv"]:
        with pytest.raises(VprdbError) as err:
            open_source(tmp_path / name)
        assert str(err.value) == f"{tmp_path / name}: cannot open video (corrupt, truncated or unsupported)"
