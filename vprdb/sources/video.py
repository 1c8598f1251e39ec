"""Video files as frames, decoded here (with `live`, the only sources not leaving decoding to `images`)."""

from __future__ import annotations

import os
from collections.abc import Iterator

import cv2

from ..errors import VprdbError
from ..images import pixel_problem
from .frame import Frame, display_name

VIDEO_EXTENSIONS = frozenset({".mp4", ".avi", ".mov", ".mkv", ".webm"})

# FFmpeg prints its own lines on stderr ("[tcp @ 0x...] Connection refused", "moov atom not found") beside
# the one-line error given here. OpenCV reads this level when its FFmpeg backend first opens a capture.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET


def utf8_name(name: str, shown: str) -> str:
    """NAME as OpenCV may be given it: it reads names as UTF-8, and a lone surrogate (a byte of a file
    name that is not UTF-8) crashed the process inside it."""
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        raise VprdbError(f"{shown}: the name is not UTF-8, which OpenCV cannot open (rename it)") from None
    return name


def open_video(path: str) -> cv2.VideoCapture:
    """An opened capture of a video file whose frames have a usable size, or a one-line VprdbError."""
    capture = cv2.VideoCapture(utf8_name(path, display_name(path)))
    if not capture.isOpened():
        capture.release()
        raise VprdbError(f"{display_name(path)}: cannot open video (corrupt, truncated or unsupported)")
    check_frame_size(capture, display_name(path))
    return capture


def check_frame_size(capture: cv2.VideoCapture, name: str) -> None:
    """Refuse (and release) a capture whose frames are too large to decode."""
    size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    problem = pixel_problem(size)
    if problem:
        capture.release()
        raise VprdbError(f"{name}: its frames are {problem}")


def video_frames(path: str, every: int) -> Iterator[Frame]:
    capture = open_video(path)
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
