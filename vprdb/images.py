"""Image bytes in, RGB uint8 out, and a one-line reason when a file cannot be used.

OpenCV does the decoding (EXIF orientation applied, grey/RGBA/16-bit/CMYK folded to 8-bit RGB). Two
things it does not do well are done here: it does not say *why* a file fails, and older builds decode a
truncated JPEG silently into a half-grey image, so the JPEG and PNG structure is checked first. A large
JPEG is decoded at 1/2, 1/4 or 1/8 scale by libjpeg itself (never below `min_size`), which bounds both
memory and time for 48-megapixel photos. An image whose header declares more than `MAX_IMAGE_PIXELS`
(64 MP) is refused before decoding, and so is content in no format we can read the size of first.
"""

from __future__ import annotations

import hashlib
import os
import struct
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import cv2
import numpy as np

from .config import MAX_IMAGE_PIXELS, WORK_SIZE
from .errors import BadFrameError, VprdbError

_SIGNATURES = (
    (b"\xff\xd8\xff", "JPEG"),
    (b"\x89PNG\r\n\x1a\n", "PNG"),
    (b"BM", "BMP"),
    (b"II*\x00", "TIFF"),
    (b"MM\x00*", "TIFF"),
    (b"GIF87a", "GIF"),
    (b"GIF89a", "GIF"),
)
# OpenCV logs its decoders' complaints on stderr ("[ERROR:0@1.2] global loadsave.cpp ..."), lines beside
# the one-line reason given here for the same file.
cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)

_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # frame headers (not DHT/JPG/DAC)
_REDUCED = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2))


def sniff_format(data: bytes) -> str | None:
    """The container format from the magic bytes, or None when it is none we know."""
    for magic, fmt in _SIGNATURES:
        if data.startswith(magic):
            return fmt
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "WebP"
    return None


def _jpeg_segments(data: bytes):
    """Yield (marker, offset of its payload, payload length) from SOI up to and including the first SOS."""
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte before a marker
            pos += 1
            continue
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:  # markers without a length
            pos += 2
            continue
        (length,) = struct.unpack_from(">H", data, pos + 2)
        yield marker, pos + 4, length - 2
        if marker == 0xDA:
            return
        pos += 2 + length


def jpeg_problem(data: bytes) -> str | None:
    """Why a JPEG byte string is incomplete, or None when its structure runs from SOI to EOI."""
    sos_end, end = None, 2
    for marker, start, length in _jpeg_segments(data):
        end = start + length
        if marker == 0xDA:
            sos_end = end
    if sos_end is None or sos_end > len(data):
        return "truncated JPEG (ends inside its headers)" if end + 4 > len(data) else "corrupt JPEG headers"
    # In entropy-coded data 0xFF is always followed by 0x00 or a restart marker, so the first FFD9
    # after the first scan header is the end of the image (progressive scans lie in between).
    if data.find(b"\xff\xd9", sos_end) < 0:
        return "truncated JPEG (no end-of-image marker)"
    return None


def _png_problem(data: bytes) -> str | None:
    if len(data) < 33 or data[12:16] != b"IHDR":
        return "truncated PNG (no image header)"
    if data.rfind(b"IEND") < 0:
        return "truncated PNG (no IEND chunk)"
    return None


def image_size(data: bytes, fmt: str | None) -> tuple[int, int] | None:
    """(width, height) from the file's header without decoding; None when the header does not say."""
    try:
        return _header_size(data, fmt)
    except struct.error:  # a header cut short
        return None


def _header_size(data: bytes, fmt: str | None) -> tuple[int, int] | None:
    if fmt == "PNG":
        return struct.unpack_from(">II", data, 16)
    if fmt == "JPEG":
        for marker, start, length in _jpeg_segments(data):
            if marker in _SOF_MARKERS and length >= 5 and start + 5 <= len(data):
                height, width = struct.unpack_from(">HH", data, start + 1)
                return width, height
        return None
    if fmt == "BMP":
        if struct.unpack_from("<I", data, 14)[0] == 12:  # the old OS/2 header: 16-bit sizes
            return struct.unpack_from("<HH", data, 18)
        width, height = struct.unpack_from("<ii", data, 18)  # a negative height means top-down rows
        return abs(width), abs(height)
    if fmt == "GIF":
        return struct.unpack_from("<HH", data, 6)
    if fmt == "WebP":
        return _webp_size(data)
    if fmt == "TIFF":
        return _tiff_size(data)
    return None


def _webp_size(data: bytes) -> tuple[int, int] | None:
    chunk = data[12:16]
    if chunk == b"VP8X":  # extended: the canvas, 24-bit sizes minus one
        w = int.from_bytes(data[24:27], "little") + 1
        h = int.from_bytes(data[27:30], "little") + 1
        return w, h
    if chunk == b"VP8L":  # lossless: 14-bit sizes minus one, after a signature byte
        bits = struct.unpack_from("<I", data, 21)[0]
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8 ":  # lossy: after the frame tag and its start code
        w, h = struct.unpack_from("<HH", data, 26)
        return w & 0x3FFF, h & 0x3FFF
    return None


def _tiff_size(data: bytes) -> tuple[int, int] | None:
    """ImageWidth and ImageLength of the first image (the one a decoder reads)."""
    order = "<" if data[:2] == b"II" else ">"
    (ifd,) = struct.unpack_from(order + "I", data, 4)
    (entries,) = struct.unpack_from(order + "H", data, ifd)
    found = {}
    for i in range(min(entries, 512)):
        tag, kind, _, value = struct.unpack_from(order + "HHI4s", data, ifd + 2 + 12 * i)
        if tag in (256, 257):
            found[tag] = struct.unpack_from(order + ("H" if kind == 3 else "I"), value)[0]
    return (found[256], found[257]) if len(found) == 2 else None


def pixel_problem(size: tuple[int, int] | None, limit: int = MAX_IMAGE_PIXELS) -> str | None:
    """Why an image of this declared size is not decoded, or None."""
    if size is None:
        return None
    width, height = size
    if width * height > limit:
        return (
            f"{width}x{height} pixels ({width * height / 1e6:.0f} MP) is above the "
            f"{limit / 1e6:.0f} MP limit (resize it first)"
        )
    return None


def _read_flag(data: bytes, fmt: str | None, min_size: tuple[int, int] | None) -> int:
    """IMREAD_REDUCED_* for a JPEG at least twice as large as needed on its shorter side, else COLOR."""
    if fmt != "JPEG" or min_size is None:
        return cv2.IMREAD_COLOR
    size = image_size(data, fmt)
    if size is None:
        return cv2.IMREAD_COLOR
    shorter, needed = min(size), max(min_size)  # orientation-free: EXIF may turn the image
    for factor, flag in _REDUCED:
        if shorter // factor >= needed:
            return flag
    return cv2.IMREAD_COLOR


def _looks_like_text(data: bytes) -> bool:
    head = data[:512]
    if b"\x00" in head:
        return False
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as e:
        return e.start > len(head) - 4  # a multi-byte character cut at the edge
    return True


def decode_image(data: bytes, name: str, *, min_size: tuple[int, int] | None = WORK_SIZE) -> np.ndarray:
    """Decode an image file's bytes to RGB uint8 (H, W, 3), EXIF orientation applied.

    A JPEG at least twice `min_size` is decoded at a reduced scale (still >= `min_size` on both sides);
    `min_size=None` always decodes at full size. Raises BadFrameError("NAME: reason") on bad input.
    """
    if not data:
        raise BadFrameError(f"{name}: empty file")
    fmt = sniff_format(data)
    if fmt is None:  # nothing we can read the size of before decoding
        kind = "looks like text" if _looks_like_text(data) else "unrecognised content"
        raise BadFrameError(f"{name}: not an image ({kind})")
    problem = jpeg_problem(data) if fmt == "JPEG" else _png_problem(data) if fmt == "PNG" else None
    if problem:
        raise BadFrameError(f"{name}: {problem}")
    problem = pixel_problem(image_size(data, fmt))
    if problem:
        raise BadFrameError(f"{name}: {problem}")
    with _decoder_output() as said:
        try:
            image = cv2.imdecode(np.frombuffer(data, np.uint8), _read_flag(data, fmt, min_size))
        except cv2.error as e:
            image, error = None, str(e).strip().splitlines()[-1]
        else:
            error = None
    if image is None:
        reason = error or (said[-1] if said else "corrupt or unsupported variant")
        raise BadFrameError(f"{name}: cannot decode {fmt} data ({reason})")
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise BadFrameError(f"{name}: unsupported pixel layout {image.dtype} {image.shape}")
    if min(image.shape[:2]) < 1:
        raise BadFrameError(f"{name}: image has no pixels")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


_DECODING = threading.Lock()


@contextmanager
def _decoder_output() -> Iterator[list[str]]:
    """What the C decoders write straight to the process's stderr ("libpng error: Not enough image data",
    "Corrupt JPEG data: ..."), kept off the terminal: the lines it held, for the reason of a failure.

    Decoding runs one at a time here; anything else written to stderr meanwhile is lost with it.
    """
    said: list[str] = []
    with _DECODING, tempfile.TemporaryFile() as sink:
        try:
            saved = os.dup(2)
        except OSError:  # no stderr at all: nothing to keep off it
            yield said
            return
        os.dup2(sink.fileno(), 2)
        try:
            yield said
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            text = sink.read(4096).decode("utf-8", "replace")
            said += [line.strip() for line in text.splitlines() if line.strip()]


def to_working(image: np.ndarray, size: tuple[int, int] = WORK_SIZE) -> np.ndarray:
    """Resize RGB to exactly `size` = (width, height): area averaging to shrink, bilinear to enlarge."""
    width, height = size
    h, w = image.shape[:2]
    if (w, h) == (width, height):
        return image
    interpolation = cv2.INTER_AREA if width <= w and height <= h else cv2.INTER_LINEAR
    return cv2.resize(image, (width, height), interpolation=interpolation)


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    """RGB uint8 -> JPEG bytes (how a map stores each place's image)."""
    ok, buffer = cv2.imencode(
        ".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise VprdbError(f"cannot encode a {image.shape} image as JPEG")
    return buffer.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes written by `encode_jpeg` -> RGB uint8."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None:
        raise VprdbError("stored image: cannot decode JPEG data")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def sha256_bytes(data: bytes) -> str:
    """Hex SHA-256 of a file's bytes: the identity that makes a re-run ingest idempotent."""
    return hashlib.sha256(data).hexdigest()
