"""Video files as frames, decoded here (the only source that does not leave decoding to `images`)."""

from __future__ import annotations

import os
from collections.abc import Iterator

import cv2

from ..errors import VprdbError
from ..images import pixel_problem
from .frame import Frame, display_name

VIDEO_EXTENSIONS = frozenset({".mp4", ".avi", ".mov", ".mkv", ".webm"})


def video_frames(path: str, every: int) -> Iterator[Frame]:
    capture = cv2.VideoCapture(path)
    if not capture.isOpened():
        capture.release()
        raise VprdbError(f"{display_name(path)}: cannot open video (corrupt, truncated or unsupported)")
    size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    problem = pixel_problem(size)
    if problem:
        capture.release()
        raise VprdbError(f"{display_name(path)}: its frames are {problem}")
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
