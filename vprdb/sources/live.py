"""Live sources: a camera, a network stream, or a video file played as one.

A reader thread takes frames as fast as the source delivers them into a one-frame slot; the consumer
always takes the newest, and each frame it takes carries `dropped`, the frames overwritten unseen since
the one taken before. A camera or stream that stops delivering is reopened with back-off (`Backoff`); one
that cannot be opened at all is a one-line VprdbError at once, within `open_timeout_s`.

Spellings: `camera:N` (OpenCV's device index N) or `/dev/videoN` for a camera; `rtsp://`, `rtsps://`,
`http://` or `https://` for a stream (read through FFmpeg).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import VprdbError
from .frame import Frame, display_name
from .video import VIDEO_EXTENSIONS, check_frame_size, open_video, utf8_name

STREAM_SCHEMES = ("rtsp://", "rtsps://", "http://", "https://")
_CAMERA = re.compile(r"camera:(\d+)|(/dev/video\d+)")
_CREDENTIALS = re.compile(r"^([a-z]+://)[^/@]*@", re.IGNORECASE)
MAX_CAMERA_INDEX = 9999  # OpenCV takes an int; above its range it raises
MIN_FPS = 0.01  # a frame every 100 s; slower paces are mistakes (1e-320 would wait for ever)
LIVE_SPELLINGS = "a video file, a camera (camera:N, /dev/videoN) or a stream URL (rtsp://, http(s)://)"


def is_live(spec: str) -> bool:
    """Whether SPEC names a camera or a network stream (a video file is live only when asked)."""
    return _CAMERA.fullmatch(spec) is not None or spec.lower().startswith(STREAM_SCHEMES)


def live_name(spec: str) -> str:
    """How a live source is shown: a URL without its user and password."""
    return display_name(_CREDENTIALS.sub(r"\1***@", spec))


@dataclass(frozen=True)
class Backoff:
    """How a lost camera or stream is reopened: waits of `first_s` doubling up to `cap_s`, `attempts` in
    all; the count starts again once a reopened source has delivered for `settle_s` (a URL that gives a
    few frames per connection and hangs up is not reopened for ever)."""

    first_s: float = 0.5
    cap_s: float = 8.0
    attempts: int = 6
    settle_s: float = 10.0

    def delay(self, attempt: int) -> float:
        return min(self.first_s * 2**attempt, self.cap_s)


@dataclass
class _Grab:
    index: int
    seconds: float  # Unix time the reader took it
    bgr: np.ndarray


class NewestSlot:
    """One frame between a reader and a consumer: a put overwrites the frame not yet taken, and counts it.

    read = taken + dropped + (1 while a frame waits).
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: _Grab | None = None
        self._unseen = 0  # overwritten since the last take
        self._closed = False
        self._error: VprdbError | None = None
        self.read = self.taken = self.dropped = 0

    def put(self, item: _Grab) -> None:
        with self._cond:
            if self._item is not None:
                self._unseen += 1
                self.dropped += 1
            self._item = item
            self.read += 1
            self._cond.notify()

    def close(self, error: VprdbError | None = None) -> None:
        """No more puts; a take still gets the frame waiting, then `error` (or the end)."""
        with self._cond:
            self._closed = True
            self._error = self._error or error
            self._cond.notify()

    def take(self, stop: threading.Event | None, poll_s: float) -> tuple[_Grab, int] | None:
        """The newest frame not taken yet and how many were dropped before it; None at the end or stop."""
        with self._cond:
            while True:
                if stop is not None and stop.is_set():
                    return None
                if self._item is not None:
                    item, unseen = self._item, self._unseen
                    self._item, self._unseen = None, 0
                    self.taken += 1
                    return item, unseen
                if self._closed:
                    if self._error is not None:
                        raise self._error
                    return None
                self._cond.wait(poll_s)


@dataclass(frozen=True)
class _Feed:
    """What to open, how it is named, and whether it is reopened when it stops (a file simply ends)."""

    name: str
    path: str | None
    open: Callable[[], cv2.VideoCapture]  # an opened capture, or a one-line VprdbError
    reopens: bool


class LiveFrames(Iterator[Frame]):
    """The frames of a live source: each `next` takes the newest frame not taken yet.

    `read`, `taken`, `dropped`: frames the reader took from the source, that `next` returned, and that
    were overwritten before a `next` came. Iteration ends at the end of a file or when `stop` is set, and
    raises VprdbError when a lost camera or stream could not be reopened. `close()` stops the reader.
    """

    def __init__(
        self,
        feed: _Feed,
        *,
        fps: float | None = None,
        stop: threading.Event | None = None,
        notify: Callable[[str], None] | None = None,
        backoff: Backoff = Backoff(),
        poll_s: float = 0.1,
    ) -> None:
        self.name = feed.name
        self._feed = feed
        self._capture = feed.open()  # before any frame: a source that cannot open fails here
        self._fps = fps
        self._stop = stop
        self._notify = notify or (lambda line: None)
        self._backoff = backoff
        self._poll_s = poll_s
        self._slot = NewestSlot()
        self._halt = threading.Event()
        self._reader = threading.Thread(target=self._read_all, name=f"live {feed.name}", daemon=True)

    @property
    def read(self) -> int:
        return self._slot.read

    @property
    def taken(self) -> int:
        return self._slot.taken

    @property
    def dropped(self) -> int:
        return self._slot.dropped

    def __next__(self) -> Frame:
        if self._halt.is_set():
            raise StopIteration
        if self._reader.ident is None:  # started by the first take, so nothing is dropped before it
            self._reader.start()
        try:
            taken = self._slot.take(self._stop, self._poll_s)
        except VprdbError:
            self.close()
            raise
        if taken is None:
            self.close()
            raise StopIteration
        grab, dropped = taken
        return Frame(
            index=grab.index,
            name=f"{self.name}#{grab.index:06d}",
            path=self._feed.path,
            image=cv2.cvtColor(grab.bgr, cv2.COLOR_BGR2RGB),
            timestamp=grab.seconds,
            dropped=dropped,
        )

    def close(self) -> None:
        """Stop the reader; one blocked in a stalled stream's read is left to end on its own."""
        self._halt.set()
        if self._reader.ident is None:
            self._capture.release()
        elif self._reader is not threading.current_thread():
            self._reader.join(timeout=1.0)

    def _read_all(self) -> None:
        capture, index, failures, opened_at = self._capture, 0, 0, time.monotonic()
        start = None
        try:
            while not self._halt.is_set():
                ok, bgr = _read(capture)
                if ok:
                    now = time.monotonic()
                    if self._fps is not None:  # a file played as a camera: frame k at start + k / fps
                        start = now if start is None else start
                        if self._halt.wait(max(0.0, start + index / self._fps - now)):
                            return
                    self._slot.put(_Grab(index, time.time(), bgr))
                    index += 1
                    if failures and now - opened_at >= self._backoff.settle_s:
                        failures = 0
                    continue
                capture.release()
                if not self._feed.reopens:
                    return
                reopened, failures = self._reopen(failures)
                if reopened is None:
                    return
                capture, opened_at = reopened, time.monotonic()
        except VprdbError as exc:
            self._slot.close(exc)
        finally:
            capture.release()
            self._slot.close()

    def _reopen(self, failures: int) -> tuple[cv2.VideoCapture | None, int]:
        """Reopen with back-off: a note per attempt; None when halted, VprdbError once out of attempts."""
        limit = self._backoff.attempts
        while failures < limit:
            delay = self._backoff.delay(failures)
            failures += 1
            self._notify(f"{self.name}: no frames; reopening in {delay:g} s (attempt {failures} of {limit})")
            if self._halt.wait(delay):
                return None, failures
            try:
                capture = self._feed.open()
            except VprdbError:
                continue
            self._notify(f"{self.name}: reopened")
            return capture, failures
        raise VprdbError(f"{self.name}: stopped delivering frames; gave up after {limit} tries to reopen it")


def _read(capture: cv2.VideoCapture) -> tuple[bool, np.ndarray | None]:
    try:
        return capture.read()
    except cv2.error:  # a stream's bytes that its decoder chokes on: as a lost stream
        return False, None


def live_frames(
    spec: str,
    *,
    fps: float | None = None,
    stop: threading.Event | None = None,
    notify: Callable[[str], None] | None = None,
    backoff: Backoff = Backoff(),
    open_timeout_s: float = 5.0,
) -> LiveFrames:
    """SPEC read live: a camera, a stream URL, or a video file (paced at `fps` frames/s when given).

    `notify` receives a one-line note per reopening attempt; a camera or stream that cannot be opened is a
    one-line VprdbError at once (within `open_timeout_s` for a stream).
    """
    if fps is not None and not (math.isfinite(fps) and fps >= MIN_FPS):
        raise VprdbError(
            f"--live-fps must be a finite number of frames per second >= {MIN_FPS:g} (got {fps})"
        )
    if not open_timeout_s > 0:
        raise VprdbError(f"open timeout must be > 0 s (got {open_timeout_s})")
    feed = _feed(spec, open_timeout_s)
    if fps is not None and feed.reopens:
        raise VprdbError(f"{feed.name}: --live-fps paces a video file; a camera or stream keeps its own pace")
    return LiveFrames(feed, fps=fps, stop=stop, notify=notify, backoff=backoff)


def _feed(spec: str, open_timeout_s: float) -> _Feed:
    camera = _CAMERA.fullmatch(spec)
    if camera is not None and camera[1] is not None and int(camera[1]) > MAX_CAMERA_INDEX:
        raise VprdbError(f"{spec}: a camera index is 0..{MAX_CAMERA_INDEX}")
    if camera is not None:
        return _Feed(spec, camera[2], lambda: _open_camera(spec, camera[1], camera[2]), reopens=True)
    if spec.lower().startswith(STREAM_SCHEMES):
        name = live_name(spec)
        return _Feed(name, None, lambda: _open_stream(spec, name, open_timeout_s), reopens=True)
    if os.path.splitext(spec)[1].lower() not in VIDEO_EXTENSIONS or not os.path.isfile(spec):
        reason = "no such file" if not os.path.exists(spec) else "not a video file"
        raise VprdbError(f"{display_name(spec)}: {reason}; --live plays {LIVE_SPELLINGS}")
    return _Feed(display_name(os.path.basename(spec)), spec, lambda: open_video(spec), reopens=False)


def _open_camera(spec: str, index: str | None, device: str | None) -> cv2.VideoCapture:
    if device is not None and not os.path.exists(device):
        raise VprdbError(f"{spec}: no such camera device")
    capture = cv2.VideoCapture(device, cv2.CAP_V4L2) if device else cv2.VideoCapture(int(index))
    if not capture.isOpened():
        capture.release()
        raise VprdbError(f"{spec}: cannot open the camera (none there, in use, or no permission)")
    check_frame_size(capture, spec)
    return capture


def _open_stream(url: str, name: str, timeout_s: float) -> cv2.VideoCapture:
    """FFmpeg's open, bounded twice: its own timeouts, and a wait here, since those do not cover every
    stage of an open (a host name lookup blocks in the C library)."""
    ms = int(timeout_s * 1000)
    params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms]
    url = utf8_name(url, name)
    opened: list[cv2.VideoCapture] = []

    def open_it() -> None:
        with contextlib.suppress(cv2.error):  # not opened, as a refused connection
            opened.append(cv2.VideoCapture(url, cv2.CAP_FFMPEG, params))

    opener = threading.Thread(target=open_it, daemon=True)
    opener.start()
    opener.join(timeout_s + 1.0)
    if opener.is_alive():  # left to finish on its own; its capture is released when it does
        raise VprdbError(f"{name}: no answer within {timeout_s:g} s")
    capture = opened[0] if opened else None
    if capture is None or not capture.isOpened():
        if capture is not None:
            capture.release()
        raise VprdbError(f"{name}: cannot open the stream (unreachable, refused, or not a video stream)")
    check_frame_size(capture, name)
    return capture
