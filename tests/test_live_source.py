"""Live sources: a video played as a camera faster than it is consumed, a stream that drops and comes back,
a camera or URL that is not there, and `vprdb query --live` on a small map.

Each frame of the test videos carries its own index as eight black or white bars, so a test can tell from
the pixels which frame it was given.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import run_cli
from datapaths import REPO

from vprdb.errors import VprdbError
from vprdb.sources import Backoff, LiveFrames, open_source
from vprdb.sources.live import live_frames

pytestmark = pytest.mark.usefixtures("one_torch_thread")

BAR = 16  # pixels per bit


def barcode(index: int, size: tuple[int, int] = (8 * BAR, 96)) -> np.ndarray:
    """A BGR frame showing `index` in binary: bar b white when bit b is set."""
    width, height = size
    image = np.zeros((height, width, 3), np.uint8)
    for bit in range(8):
        if index >> bit & 1:
            image[:, bit * BAR : (bit + 1) * BAR] = 255
    return image


def read_barcode(rgb: np.ndarray) -> int:
    return sum(1 << b for b in range(8) if rgb[:, b * BAR + 4 : (b + 1) * BAR - 4].mean() > 128)


def write_clip(path: Path, count: int, fps: float = 25.0) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (8 * BAR, 96))
    assert writer.isOpened()
    for i in range(count):
        writer.write(barcode(i))
    writer.release()
    return path


# ------------------------------------------------------------------------------ newest-frame semantics


def test_a_video_played_faster_than_it_is_consumed_gives_the_newest_frame_and_counts_the_dropped(tmp_path):
    clip = write_clip(tmp_path / "clip.avi", 120)  # 4.8 s at its own 25 fps, played at 250 fps
    frames = open_source(clip, live=True, live_fps=250)
    assert isinstance(frames, LiveFrames)
    taken, previous = [], -1
    while True:
        produced = frames.read  # every frame up to produced - 1 exists before this take
        try:
            frame = next(frames)
        except StopIteration:
            break
        assert frame.index >= produced - 1, f"took frame {frame.index} while {produced - 1} was there"
        assert read_barcode(frame.image) == frame.index  # the pixels are those of that frame
        assert frame.dropped == frame.index - previous - 1  # exactly the frames between the two taken
        assert frame.name == f"clip.avi#{frame.index:06d}" and frame.data is None
        taken.append(frame)
        previous = frame.index
        time.sleep(0.03)  # a localizer at ~30 fps
    dropped = sum(f.dropped for f in taken)
    assert dropped > 0 and frames.dropped == dropped
    assert len(taken) + dropped == frames.read == 120
    assert taken[-1].index == 119  # the stream's last frame is always answered
    assert frames.taken == len(taken)


def test_a_consumer_faster_than_the_source_gets_every_frame_once_and_waits_for_the_next(tmp_path):
    clip = write_clip(tmp_path / "clip.avi", 8)
    start = time.perf_counter()
    frames = list(open_source(clip, live=True, live_fps=10))  # 100 ms apart: ample for a busy machine
    assert [f.index for f in frames] == list(range(8))
    assert [read_barcode(f.image) for f in frames] == list(range(8))
    assert {f.dropped for f in frames} == {0}
    assert time.perf_counter() - start >= 7 / 10 * 0.9  # paced as a camera, not as fast as it decodes


def test_unpaced_a_live_file_is_read_as_fast_as_it_decodes(tmp_path):
    clip = write_clip(tmp_path / "clip.avi", 60)
    frames = open_source(clip, live=True)
    first = next(frames)  # the reader may be ahead already, to the end on a busy machine
    time.sleep(1.0)  # far longer than decoding 60 small frames takes
    taken = [first, *frames]
    assert len(taken) <= 2 and taken[-1].index == 59  # the next take found the last frame
    assert sum(f.dropped for f in taken) == 60 - len(taken)


def test_setting_stop_ends_a_live_source_at_once_and_stops_its_reader(tmp_path):
    clip = write_clip(tmp_path / "clip.avi", 200)
    stop = threading.Event()
    frames = open_source(clip, live=True, live_fps=20, stop=stop)  # 10 s of video
    next(frames)
    stop.set()
    start = time.perf_counter()
    assert list(frames) == []
    assert time.perf_counter() - start < 1.0
    read = frames.read
    time.sleep(0.3)
    assert frames.read == read < 20  # the reader stopped with it


# ----------------------------------------------------------------------------------- network streams


class MjpegServer:
    """An HTTP MJPEG camera (multipart/x-mixed-replace, as IP cameras serve): each of the first
    `connections` connections sends `per_connection` frames numbered on from the last, then hangs up;
    later connections are refused with 503."""

    def __init__(self, connections: int, per_connection: int, interval_s: float = 0.01) -> None:
        self.served = 0
        self.connections = 0
        owner = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_GET(self):
                owner.connections += 1
                if owner.connections > connections:
                    self.send_error(503)
                    return
                self.send_response(200)
                self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
                self.end_headers()
                for _ in range(per_connection):
                    jpg = cv2.imencode(".jpg", barcode(owner.served))[1].tobytes()
                    head = b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(jpg)
                    self.wfile.write(head + jpg + b"\r\n")
                    self.wfile.flush()
                    owner.served += 1
                    time.sleep(interval_s)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/video.mjpg"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def test_a_stream_that_drops_is_reopened_with_backoff_and_given_up_after_the_last_attempt():
    server = MjpegServer(connections=2, per_connection=10)
    notes: list[str] = []
    backoff = Backoff(first_s=0.05, cap_s=0.1, attempts=3, settle_s=0.0)
    try:
        frames = live_frames(server.url, notify=notes.append, backoff=backoff)
        got = []
        with pytest.raises(VprdbError) as err:
            for frame in frames:
                got.append(frame)
    finally:
        server.close()
    indices = [read_barcode(f.image) for f in got]
    assert indices == sorted(indices) and indices[-1] == 19  # frames of both connections, the last too
    assert [f.index for f in got] == indices  # the count runs on across the reconnection
    assert len(got) + sum(f.dropped for f in got) == frames.read == 20
    name = server.url
    assert str(err.value) == f"{name}: stopped delivering frames; gave up after 3 tries to reopen it"
    assert notes == [
        f"{name}: no frames; reopening in 0.05 s (attempt 1 of 3)",
        f"{name}: reopened",
        f"{name}: no frames; reopening in 0.05 s (attempt 1 of 3)",
        f"{name}: no frames; reopening in 0.1 s (attempt 2 of 3)",
        f"{name}: no frames; reopening in 0.1 s (attempt 3 of 3)",
    ]
    assert server.connections == 5


def test_a_url_that_gives_a_few_frames_per_connection_is_not_reopened_for_ever():
    server = MjpegServer(connections=100, per_connection=3)  # reconnects "succeed", the stream never runs
    backoff = Backoff(first_s=0.02, cap_s=0.02, attempts=3, settle_s=5.0)
    try:
        frames = live_frames(server.url, backoff=backoff)
        with pytest.raises(VprdbError, match="gave up after 3 tries to reopen it"):
            list(frames)
    finally:
        server.close()
    assert server.connections == 4  # the first, then one per attempt: none ran long enough to settle
    assert frames.read == 12


def test_back_off_doubles_from_half_a_second_to_a_cap():
    assert [Backoff().delay(i) for i in range(6)] == [0.5, 1.0, 2.0, 4.0, 8.0, 8.0]


def test_an_unreachable_url_fails_at_once_in_one_line():
    for url in ("rtsp://127.0.0.1:9/none", "http://127.0.0.1:9/none"):
        start = time.perf_counter()
        with pytest.raises(VprdbError) as err:
            open_source(url, live=True)
        assert time.perf_counter() - start < 3.0
        assert (
            str(err.value) == f"{url}: cannot open the stream (unreachable, refused, or not a video stream)"
        )


def test_a_server_that_never_answers_is_given_up_after_the_open_timeout():
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen(4)  # connections are accepted by the kernel; nothing is ever sent back
    url = f"rtsp://127.0.0.1:{silent.getsockname()[1]}/stream"
    try:
        start = time.perf_counter()
        with pytest.raises(VprdbError) as err:
            live_frames(url, open_timeout_s=1.0)
        took = time.perf_counter() - start
    finally:
        silent.close()
    assert took < 3.0
    assert str(err.value).startswith(f"{url}: ") and "\n" not in str(err.value)


def test_a_url_outside_query_is_refused_without_showing_its_password():
    with pytest.raises(VprdbError) as err:
        open_source("rtsp://admin:secret@10.0.0.7/live")
    assert (
        str(err.value)
        == "rtsp://***@10.0.0.7/live: a camera or stream is a live source; `vprdb query` reads it"
    )


# -------------------------------------------------------------------------------------------- cameras


def test_a_missing_camera_is_one_line_at_once():
    if os.path.exists("/dev/video99"):
        pytest.skip("this machine has a /dev/video99")
    start = time.perf_counter()
    with pytest.raises(VprdbError) as err:
        open_source("/dev/video99", live=True)
    assert str(err.value) == "/dev/video99: no such camera device"
    with pytest.raises(VprdbError) as err:
        open_source("camera:99")  # a camera spec is live without being told
    assert str(err.value) == "camera:99: a camera or stream is a live source; `vprdb query` reads it"
    with pytest.raises(VprdbError) as err:
        open_source("camera:99", live=True)
    assert str(err.value) == "camera:99: cannot open the camera (none there, in use, or no permission)"
    assert time.perf_counter() - start < 3.0


def test_options_that_do_not_fit_a_live_source_are_refused(tmp_path):
    clip = write_clip(tmp_path / "clip.avi", 5)
    (tmp_path / "frames").mkdir()
    cases = [
        ({"live": True, "every": 2}, "clip.avi: --every does not apply to a live source"),
        ({"live": True, "live_fps": 0.0}, "--live-fps must be a finite number of frames per second >= 0.01"),
        ({"live": True, "live_fps": 1e-320}, "frames per second >= 0.01 (got 1e-320)"),
        ({"live": True, "live_fps": float("nan")}, "frames per second >= 0.01 (got nan)"),
    ]
    for kwargs, message in cases:
        with pytest.raises(VprdbError) as err:
            open_source(clip, **kwargs)
        assert message in str(err.value)
    with pytest.raises(VprdbError, match="frames: not a video file; --live plays a video file, a camera"):
        open_source(tmp_path / "frames", live=True)
    with pytest.raises(VprdbError, match="gone.mp4: no such file; --live plays"):
        open_source(tmp_path / "gone.mp4", live=True)
    with pytest.raises(VprdbError, match="--live-fps paces a video file; a camera or stream keeps its own"):
        open_source("rtsp://127.0.0.1:9/none", live=True, live_fps=10)


def test_a_non_live_video_has_no_dropped_count(tmp_path):
    clip = write_clip(tmp_path / "clip.avi", 3)
    assert [f.dropped for f in open_source(clip)] == [None, None, None]


# ------------------------------------------------------------------------------------ `vprdb query`


def street_clip(small_map: Path, path: Path, repeat: int) -> Path:
    """The small map's query traverse as a video, each frame shown `repeat` times."""
    images = [cv2.imread(str(p)) for p in sorted((small_map.parent / "query").glob("*.jpg"))]
    height, width = images[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (width, height))
    for image in images:
        for _ in range(repeat):
            writer.write(image)
    writer.release()
    return path


def test_query_of_a_video_played_live_answers_the_newest_frames_and_says_what_it_dropped(small_map, tmp_path):
    clip = street_clip(small_map, tmp_path / "street.avi", repeat=3)  # 36 frames, 1.2 s at 30 fps
    proc = run_cli("query", str(small_map), str(clip), "--live-fps", "30", timeout=300)
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert lines and all("place" in line for line in lines)
    dropped = [line["dropped"] for line in lines]
    assert sum(dropped) > 0  # a frame takes longer to localize than the 33 ms to the next
    assert len(lines) + sum(dropped) == 36
    assert lines[-1]["frame"] == "street.avi#000035"
    assert f"street.avi: 36 frames read, {len(lines)} answered, {sum(dropped)} dropped" in proc.stderr


def test_query_of_a_bad_url_or_a_live_option_misused_is_one_line_before_any_model_loads(small_map):
    for args, message in [
        (["rtsp://127.0.0.1:9/none"], "rtsp://127.0.0.1:9/none: cannot open the stream"),
        (["camera:0", "--every", "2"], "camera:0: --every does not apply to a live source"),
    ]:
        start = time.perf_counter()
        proc = run_cli("query", str(small_map), *args, check=False, timeout=60)
        assert proc.returncode == 1 and proc.stdout == ""
        assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]  # one line, nothing beside it
        assert proc.stderr.startswith(f"error: {message}")
        assert time.perf_counter() - start < 20  # no model was loaded for it


def test_ctrl_c_ends_a_live_query_cleanly_with_its_totals(small_map, tmp_path):
    clip = street_clip(small_map, tmp_path / "street.avi", repeat=10)  # 120 frames, 24 s at 5 fps
    proc = subprocess.Popen(
        [sys.executable, "-m", "vprdb", "query", str(small_map), str(clip), "--live-fps", "5"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),  # as at a terminal
    )
    try:
        first = json.loads(proc.stdout.readline())
        assert first["frame"].startswith("street.avi#") and "dropped" in first
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "interrupted" not in err
    totals = [line for line in err.splitlines() if line.startswith("street.avi: ")]
    assert len(totals) == 1 and "frames read" in totals[0]
    assert len(out.splitlines()) < 5  # it stopped at the next frame, not at the end of the video
