"""Image files as frames: a folder (optionally watched for new files), a glob pattern, paths on stdin."""

from __future__ import annotations

import fnmatch
import glob
import os
import threading
from collections.abc import Iterable, Iterator
from typing import TextIO

from ..errors import VprdbError
from .frame import IMAGE_EXTENSIONS, Frame, display_name, is_image_name, natural_key, read_file


def _file_frame(index: int, path: str) -> Frame:
    data, error = read_file(path)
    return Frame(index=index, name=display_name(os.path.basename(path)), path=path, data=data, error=error)


def _listed(entry: os.DirEntry) -> bool:
    """An image file, or a symbolic link that does not lead to one (read_file says why it is skipped)."""
    try:
        return entry.is_file() or entry.is_symlink()
    except OSError:  # a link that loops: its own frame reports it, the rest of the folder goes on
        return True


def list_images(folder: str) -> list[str]:
    try:
        with os.scandir(folder) as entries:
            names = [e.name for e in entries if is_image_name(e.name) and _listed(e)]
    except OSError as e:
        raise VprdbError(f"{display_name(folder)}: cannot list folder ({e.strerror or e})") from None
    return sorted(names, key=natural_key)


def path_frames(paths: Iterable[str], every: int, start: int = 0) -> Iterator[Frame]:
    for index, path in enumerate(paths, start):
        if index % every == 0:
            yield _file_frame(index, path)


def _follow(folder: str, seen: set[str], start: int, every: int, poll_s: float, stop) -> Iterator[Frame]:
    """New image files of `folder`, each taken once its size and mtime held still across two polls."""
    pending: dict[str, tuple[int, int]] = {}
    index = start
    while True:
        try:
            if stop.wait(poll_s):
                return
        except KeyboardInterrupt:
            return
        ready = []
        for name in list_images(folder):
            if name in seen:
                continue
            try:
                st = os.stat(os.path.join(folder, name))
            except OSError:
                pending.pop(name, None)
                continue
            signature = (st.st_size, st.st_mtime_ns)
            if pending.get(name) == signature:
                ready.append(name)
            else:
                pending[name] = signature
        for name in sorted(ready, key=natural_key):
            seen.add(name)
            del pending[name]
            if index % every == 0:
                yield _file_frame(index, os.path.join(folder, name))
            index += 1


def folder_frames(folder: str, every: int, follow: bool, poll_s: float, stop) -> Iterator[Frame]:
    names = list_images(folder)
    if not names and not follow:
        exts = ", ".join(sorted(e[1:] for e in IMAGE_EXTENSIONS))
        raise VprdbError(f"{display_name(folder)}: no image files ({exts})")

    def frames():
        yield from path_frames((os.path.join(folder, n) for n in names), every)
        if follow:
            yield from _follow(folder, set(names), len(names), every, poll_s, stop or threading.Event())

    return frames()


def glob_frames(pattern: str, every: int) -> Iterator[Frame]:
    found = _recursive_glob(pattern) if "**" in pattern else glob.glob(pattern)
    paths = [p for p in found if is_image_name(p) and (os.path.isfile(p) or os.path.islink(p))]
    if not paths:
        raise VprdbError(f"{display_name(pattern)}: no image files match")
    return path_frames(sorted(paths, key=natural_key), every)


def _recursive_glob(pattern: str) -> list[str]:
    """What glob.glob(pattern, recursive=True) finds, each real folder visited once.

    glob follows links to folders without noticing a loop: a link to its own parent repeats every file
    40 times (the kernel's link limit), and two such links make it 2^40 paths, a run that never ends.
    """
    parts = pattern.split(os.sep)
    fixed = next(i for i, part in enumerate(parts) if glob.has_magic(part))
    root = os.sep.join(parts[:fixed]) or ("." if not pattern.startswith(os.sep) else os.sep)
    wanted = [p for p in parts[fixed:] if p]
    seen: set[tuple[int, int]] = set()
    found = []
    for folder, subfolders, files in os.walk(root, followlinks=True):
        try:
            st = os.stat(folder)
        except OSError:
            subfolders[:] = []
            continue
        if (st.st_dev, st.st_ino) in seen:  # reached again through a link: already walked
            subfolders[:] = []
            continue
        seen.add((st.st_dev, st.st_ino))
        subfolders[:] = [d for d in subfolders if not d.startswith(".")]  # as glob: no hidden folders
        rel = os.path.relpath(folder, root)
        here = [] if rel == os.curdir else rel.split(os.sep)
        found += [os.path.join(folder, f) for f in files if _matches(wanted, [*here, f])]
    if not fixed:  # a relative pattern starting with a wildcard: names as glob gives them, without ./
        found = [os.path.relpath(p) for p in found]
    return found


def _matches(pattern: list[str], parts: list[str]) -> bool:
    """Path components against glob components, where '**' stands for any number of folders."""
    if not pattern:
        return not parts
    if pattern[0] == "**":
        return any(_matches(pattern[1:], parts[i:]) for i in range(len(parts) + 1))
    return (
        bool(parts)
        and not parts[0].startswith(".")
        and fnmatch.fnmatchcase(parts[0], pattern[0])
        and _matches(pattern[1:], parts[1:])
    )


def stdin_paths(stream: TextIO) -> Iterator[str]:
    """Non-blank lines as paths, read as they arrive; bytes that are not UTF-8 survive (surrogateescape)."""
    binary = getattr(stream, "buffer", None)
    lines = (os.fsdecode(line) for line in binary) if binary is not None else stream
    for line in lines:
        path = line.strip()
        if path:
            yield path
