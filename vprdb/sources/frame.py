"""The Frame every source yields, and the helpers the sources share.

`entry_frames` reads the paths that a manifest or a .mat file lists relative to its folder, and refuses
those that resolve outside it unless they are allowed.
"""

from __future__ import annotations

import errno
import os
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace

import numpy as np

IMAGE_EXTENSIONS = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"})
OUTSIDE = "outside the manifest folder (use --allow-outside)"


@dataclass
class Frame:
    """One frame of a source; `index` is its rank in the whole source, before `every` thinned it."""

    index: int
    name: str  # display name, printable: file name, manifest entry, or "clip.mp4#000120"
    path: str | None = None  # the original path (non-UTF-8 bytes kept as surrogate escapes)
    data: bytes | None = None  # the encoded file's bytes; None for video frames
    image: np.ndarray | None = None  # RGB uint8 for video frames
    x: float | None = None
    y: float | None = None
    lat: float | None = None
    lon: float | None = None
    timestamp: float | None = None  # seconds (Unix time, or offset into a video)
    error: str | None = None  # the reason this frame cannot be used; report as f"{name}: {error}"
    dropped: int | None = None  # live sources only: frames skipped unseen since the one taken before


def display_name(name: str) -> str:
    """A printable form of a file name: bytes that are not UTF-8 are shown as \\xNN escapes."""
    return os.fsencode(name).decode("utf-8", "backslashreplace")


def natural_key(name: str) -> tuple:
    """Sort key that puts Image2 before Image10 (case-insensitive, digit runs compared as numbers)."""
    parts = re.split(r"(\d+)", name.casefold())
    return tuple(int(p) if i % 2 else p for i, p in enumerate(parts)), name


def is_image_name(name: str) -> bool:
    base = os.path.basename(name)
    return not base.startswith(".") and os.path.splitext(base)[1].lower() in IMAGE_EXTENSIONS


NUL_IN_PATH = "the path holds a NUL byte (no file can have that name)"


def read_file(path: str) -> tuple[bytes | None, str | None]:
    """(bytes, None) or (None, one-line reason)."""
    if "\0" in path:  # a line of stdin or a manifest can hold one; open() would raise ValueError
        return None, NUL_IN_PATH
    try:
        with open(path, "rb") as f:
            return f.read(), None
    except FileNotFoundError:
        if os.path.islink(path):
            return None, "dangling symbolic link (its target is missing)"
        return None, "file not found"
    except IsADirectoryError:
        return None, "is a folder, not an image file"
    except PermissionError:
        return None, "permission denied"
    except OSError as e:
        if e.errno == errno.ELOOP:
            return None, "symbolic link loop (the link leads back to itself)"
        return None, f"cannot read ({e.strerror or e})"


def _inside(path: str, root: str) -> bool:
    return os.path.commonpath([path, root]) == root


def entry_frames(
    entries: Iterable[tuple[int, str, dict]], root: str, every: int, allow_outside: bool
) -> Iterator[Frame]:
    """Frames of paths listed relative to `root` (manifest rows, .mat lists), read and contained."""
    real_root = os.path.realpath(root)
    for index, entry, fields in entries:
        if index % every:
            continue
        frame = Frame(index=index, name=display_name(entry) or f"entry {index}", **fields)
        if not entry:
            yield replace(frame, error="empty path")
            continue
        if "\0" in entry:
            yield replace(frame, error=NUL_IN_PATH)
            continue
        frame.path = os.path.normpath(os.path.join(root, entry))
        resolved = os.path.realpath(frame.path)
        if not allow_outside and not _inside(resolved, real_root):
            frame.error = OUTSIDE
        if frame.error is None:
            frame.data, frame.error = read_file(resolved)
        yield frame
