"""Decoding real, deliberately broken and unusual image files that the tests write themselves."""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from datapaths import NORDLAND

from vprdb.errors import BadFrameError
from vprdb.geo import latlon_to_local
from vprdb.images import decode_image, decode_jpeg, encode_jpeg, sha256_bytes, to_working


def textured(h: int = 120, w: int = 160, seed: int = 0) -> np.ndarray:
    """An RGB image with structure at several scales (noise alone would not survive JPEG)."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 8 + 1, w // 8 + 1, 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def jpeg_bytes(rgb: np.ndarray, quality: int = 92) -> bytes:
    ok, buffer = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    assert ok
    return buffer.tobytes()


def png_bytes(array: np.ndarray) -> bytes:
    ok, buffer = cv2.imencode(".png", array)
    assert ok
    return buffer.tobytes()


def segment(marker: int, payload: bytes) -> bytes:
    return b"\xff" + bytes([marker]) + struct.pack(">H", len(payload) + 2) + payload


def with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    """Insert an APP1 Exif segment whose IFD0 holds only Orientation (tag 0x0112, SHORT)."""
    ifd = struct.pack("<H", 1) + struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack("<I", 0)
    tiff = b"II*\x00" + struct.pack("<I", 8) + ifd
    return jpeg[:2] + segment(0xE1, b"Exif\x00\x00" + tiff) + jpeg[2:]


def split_jpeg(jpeg: bytes) -> tuple[list[tuple[int, bytes]], bytes]:
    """The header segments of a baseline JPEG up to SOS, and its entropy-coded scan."""
    pos, segments = 2, []
    while True:
        marker = jpeg[pos + 1]
        (length,) = struct.unpack_from(">H", jpeg, pos + 2)
        segments.append((marker, jpeg[pos + 4 : pos + 2 + length]))
        pos += 2 + length
        if marker == 0xDA:
            return segments, jpeg[pos : jpeg.rindex(b"\xff\xd9")]


def cmyk_jpeg(planes: list[np.ndarray]) -> bytes:
    """A 4-component Adobe CMYK JPEG, assembled from four greyscale JPEG scans.

    Nothing installed writes CMYK, but a sequential JPEG may code each component in its own scan, and a
    one-component scan is byte for byte the scan of a greyscale JPEG with the same tables. Values are
    stored inverted, as Photoshop does (255 = no ink), which is what an Adobe APP14 marker announces.
    """
    parts = [split_jpeg(cv2.imencode(".jpg", p, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()) for p in planes]
    tables = [[(m, p) for m, p in segs if m in (0xDB, 0xC4)] for segs, _ in parts]
    assert all(t == tables[0] for t in tables), "the four scans must share quantisation and Huffman tables"
    h, w = planes[0].shape
    out = b"\xff\xd8" + segment(0xEE, b"Adobe" + struct.pack(">HHHB", 100, 0, 0, 0))  # transform 0: CMYK
    out += b"".join(segment(m, p) for m, p in tables[0] if m == 0xDB)
    components = b"".join(bytes([i + 1, 0x11, 0]) for i in range(4))
    out += segment(0xC0, bytes([8]) + struct.pack(">HH", h, w) + bytes([4]) + components)
    out += b"".join(segment(m, p) for m, p in tables[0] if m == 0xC4)
    for i, (_, scan) in enumerate(parts):
        out += segment(0xDA, bytes([1, i + 1, 0x00, 0, 63, 0])) + scan
    return out + b"\xff\xd9"


def test_a_jpeg_decodes_to_rgb_in_the_right_channel_order():
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 0] = 220  # red
    out = decode_image(jpeg_bytes(rgb), "red.jpg")
    assert out.shape == (48, 64, 3) and out.dtype == np.uint8
    assert out[..., 0].mean() > 200 and out[..., 2].mean() < 20


@pytest.mark.parametrize("keep", [0.5, 0.9])
def test_a_truncated_jpeg_is_refused_with_its_name_and_reason(keep):
    data = jpeg_bytes(textured())
    with pytest.raises(BadFrameError) as err:
        decode_image(data[: int(len(data) * keep)], "cut.jpg")
    assert str(err.value) == "cut.jpg: truncated JPEG (no end-of-image marker)"


def test_a_jpeg_cut_inside_its_headers_is_called_truncated():
    with pytest.raises(BadFrameError, match=r"^head\.jpg: truncated JPEG \(ends inside its headers\)$"):
        decode_image(jpeg_bytes(textured())[:100], "head.jpg")


def test_a_jpeg_missing_only_its_last_bytes_is_refused():
    with pytest.raises(BadFrameError, match="truncated JPEG"):
        decode_image(jpeg_bytes(textured())[:-2], "nearly.jpg")


def test_a_progressive_jpeg_decodes_and_a_cut_one_is_refused():
    bgr = cv2.cvtColor(textured(), cv2.COLOR_RGB2BGR)
    data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    assert decode_image(data, "p.jpg").shape == (120, 160, 3)
    with pytest.raises(BadFrameError, match="truncated JPEG"):
        decode_image(data[: len(data) * 2 // 3], "p.jpg")


def test_bytes_after_the_end_of_a_jpeg_are_tolerated():
    data = jpeg_bytes(textured()) + b"\x00" * 64 + b"trailer written by some cameras"
    assert decode_image(data, "trailer.jpg").shape == (120, 160, 3)


def test_a_zero_byte_file_is_called_empty():
    with pytest.raises(BadFrameError, match=r"^zero\.jpg: empty file$"):
        decode_image(b"", "zero.jpg")


def test_a_text_file_named_jpg_is_not_an_image():
    with pytest.raises(BadFrameError, match=r"^notes\.jpg: not an image \(looks like text\)$"):
        decode_image(b"lat,lon\n52.5,13.4\n", "notes.jpg")


def test_random_bytes_are_not_an_image():
    junk = np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    with pytest.raises(BadFrameError, match=r"^junk\.png: not an image \(unrecognised content\)$"):
        decode_image(b"\x00" + junk, "junk.png")


def test_a_truncated_png_is_refused():
    data = png_bytes(textured())
    with pytest.raises(BadFrameError, match=r"^cut\.png: truncated PNG"):
        decode_image(data[: len(data) // 2], "cut.png")


def test_a_png_with_broken_pixel_data_names_the_format():
    data = bytearray(png_bytes(textured()))
    idat = data.index(b"IDAT")
    data[idat + 8 : idat + 400] = bytes(392)  # zlib stream destroyed, chunk layout intact
    with pytest.raises(BadFrameError, match=r"^bad\.png: cannot decode PNG data"):
        decode_image(bytes(data), "bad.png")


def test_every_error_is_one_line():
    cases = [b"", b"hello", jpeg_bytes(textured())[:500], png_bytes(textured())[:60]]
    for data in cases:
        with pytest.raises(BadFrameError) as err:
            decode_image(data, "x.jpg")
        assert "\n" not in str(err.value) and str(err.value).startswith("x.jpg: ")


def test_a_16_bit_png_is_scaled_to_8_bit():
    rng = np.random.default_rng(2)
    deep = rng.integers(0, 65536, (32, 48, 3), dtype=np.uint16)
    out = decode_image(png_bytes(deep), "deep.png")
    assert out.dtype == np.uint8
    expected = cv2.cvtColor((deep >> 8).astype(np.uint8), cv2.COLOR_BGR2RGB)
    assert np.abs(out.astype(int) - expected).max() <= 1


def test_a_grayscale_png_becomes_three_equal_channels():
    grey = textured()[..., 1]
    out = decode_image(png_bytes(grey), "grey.png")
    assert out.shape == (*grey.shape, 3)
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], grey)


def test_an_rgba_png_drops_its_alpha():
    rgb = textured()
    rgba = np.dstack([cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), np.full(rgb.shape[:2], 10, np.uint8)])
    out = decode_image(png_bytes(rgba), "alpha.png")
    np.testing.assert_array_equal(out, rgb)


def test_a_cmyk_jpeg_decodes_to_the_colour_it_encodes():
    h, w = 48, 64
    c, m, y, k = (np.full((h, w), v, np.uint8) for v in (200, 100, 50, 255))
    c[:, : w // 2] = 30
    data = cmyk_jpeg([c, m, y, k])
    assert data[6:11] == b"Adobe"
    out = decode_image(data, "print.jpg").astype(int)
    assert out.shape == (h, w, 3)
    # Inverted CMYK with K=255 (no black ink) is R=C, G=M, B=Y.
    assert np.abs(out[:, w // 2 + 4 :] - [200, 100, 50]).max() <= 3
    assert np.abs(out[:, : w // 2 - 4] - [30, 100, 50]).max() <= 3


@pytest.mark.parametrize(
    ("orientation", "corner"),
    [(1, "top-left"), (3, "bottom-right"), (6, "top-right"), (8, "bottom-left")],
)
def test_an_exif_rotated_jpeg_is_turned_upright(orientation, corner):
    rgb = np.zeros((40, 80, 3), np.uint8)
    rgb[:20, :40] = (255, 0, 0)  # red in the stored top-left quadrant
    out = decode_image(with_exif_orientation(jpeg_bytes(rgb), orientation), "phone.jpg")
    assert out.shape == ((40, 80, 3) if orientation in (1, 3) else (80, 40, 3))
    h, w = out.shape[:2]
    ys, xs = np.nonzero(out[..., 0] > 128)
    vertical = "top" if ys.mean() < h / 2 else "bottom"
    horizontal = "left" if xs.mean() < w / 2 else "right"
    assert f"{vertical}-{horizontal}" == corner


def test_a_tiny_64x32_image_decodes_and_enlarges_to_working_size():
    rgb = textured(32, 64)
    out = decode_image(png_bytes(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)), "tiny.png")
    assert out.shape == (32, 64, 3)
    work = to_working(out)
    assert work.shape == (480, 640, 3)
    assert abs(work.mean() - rgb.mean()) < 2


@pytest.mark.realdata
def test_the_nordland_64x32_images_decode():
    folder = NORDLAND / "reference"
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent")
    files = sorted(folder.iterdir())[:20]
    assert files
    for path in files:
        image = decode_image(path.read_bytes(), path.name)
        assert image.shape == (32, 64, 3)
        assert to_working(image).shape == (480, 640, 3)


PEAK_SCRIPT = """
import resource, sys, time
import numpy as np
from vprdb.images import decode_image, to_working
data = open(sys.argv[1], "rb").read()
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
start = time.perf_counter()
image = decode_image(data, "huge.jpg")
seconds = time.perf_counter() - start
grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
work = to_working(image)
print(image.shape[0], image.shape[1], seconds, grown, work[240, 100, 0], work[100, 500, 1])
"""


def test_a_huge_jpeg_decodes_at_reduced_scale_in_bounded_time_and_memory(tmp_path):
    big = np.zeros((6000, 8000, 3), np.uint8)
    big[:, :4000] = (0, 0, 200)  # left half red (BGR)
    big[:3000, 4000:] = (0, 200, 0)  # top right green
    path = tmp_path / "huge.jpg"
    assert cv2.imwrite(str(path), big)
    del big
    # A fresh process, so that the peak resident size measures the decode alone.
    out = subprocess.run(
        [sys.executable, "-c", PEAK_SCRIPT, str(path)],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[1],
    ).stdout.split()
    h, w, seconds, grown_kib, red, green = int(out[0]), int(out[1]), float(out[2]), *map(int, out[3:])
    assert (h, w) == (750, 1000)  # 1/8 scale, still above 640x480
    assert seconds < 0.5
    assert grown_kib / 1024 < 40  # a full decode would need 137 MiB for the pixels alone
    assert red > 180 and green > 180


def test_reduction_never_goes_below_the_size_asked_for():
    data = jpeg_bytes(textured(1400, 1800))
    assert decode_image(data, "a.jpg").shape == (700, 900, 3)  # 1/4 would give 350 < 640
    assert decode_image(data, "a.jpg", min_size=(320, 240)).shape == (350, 450, 3)
    assert decode_image(data, "a.jpg", min_size=None).shape == (1400, 1800, 3)
    assert decode_image(jpeg_bytes(textured(1200, 1600)), "b.jpg").shape == (1200, 1600, 3)


def test_to_working_resizes_to_exactly_the_size_asked():
    assert to_working(textured(300, 500), (640, 480)).shape == (480, 640, 3)
    assert to_working(textured(960, 1280), (320, 240)).shape == (240, 320, 3)
    same = textured(480, 640)
    assert to_working(same) is same


def test_a_jpeg_round_trip_keeps_the_image():
    rgb = textured(480, 640)
    back = decode_jpeg(encode_jpeg(rgb, quality=95))
    assert back.shape == rgb.shape
    assert np.abs(back.astype(int) - rgb).mean() < 4


def test_sha256_is_the_hex_digest_of_the_bytes():
    assert sha256_bytes(b"abc") == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"


def ecef(lat, lon):
    """Exact WGS84 Earth-centred coordinates (metres) of points at height 0."""
    a, e2 = 6378137.0, 6.69437999014e-3
    la, lo = np.radians(lat), np.radians(lon)
    n = a / np.sqrt(1 - e2 * np.sin(la) ** 2)
    return np.stack([n * np.cos(la) * np.cos(lo), n * np.cos(la) * np.sin(lo), n * (1 - e2) * np.sin(la)], -1)


def test_latlon_becomes_east_north_metres():
    x, y = latlon_to_local(45.1, 7.0, (45.0, 7.0))
    assert abs(x) < 1e-6 and abs(y - 11113.2) < 11  # 1 degree of latitude at 45 N is ~111,132 m
    x, y = latlon_to_local(60.0, 10.1, (60.0, 10.0))
    assert abs(x - 5580.0) < 10 and abs(y) < 5  # 1 degree of longitude at 60 N is ~55,800 m


@pytest.mark.parametrize("origin", [(0.0, 0.0), (-33.9, 151.2), (52.5, 13.4), (68.4, 17.4), (10.0, 179.9)])
def test_local_distances_are_within_half_a_percent_out_to_50_km(origin):
    rng = np.random.default_rng(3)
    bearing = rng.uniform(0, 2 * np.pi, 200)
    dist = rng.uniform(100, 50_000, 200)
    lat = origin[0] + np.degrees(dist * np.cos(bearing) / 6.37e6)
    lon = origin[1] + np.degrees(dist * np.sin(bearing) / (6.37e6 * np.cos(np.radians(origin[0]))))
    x, y = latlon_to_local(lat, lon, origin)  # vectorised over arrays
    assert x.shape == (200,)
    chord = np.linalg.norm(ecef(lat, lon) - ecef(*origin), axis=1)  # arc = chord within 1e-6 here
    relative = np.abs(np.hypot(x, y) - chord) / chord
    assert relative.max() < 0.005
