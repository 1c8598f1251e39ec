"""Deterministic synthetic street traverses: the embedded demo and the tests' data, with no external files.

A straight street runs along world x (y to the left, z up). Both sides are lined by facade planes made of
seeded segments (bricks or plaster, window grids, shop fronts, posters with blobs and text strokes), so
places far apart look different to a global descriptor while each place keeps repeatable high-frequency
detail for local features. Nearer the camera, on the kerb line, stand distractors: the same car, lamp post,
tree and bus-stop sign, identical every few metres, which is what environment-specific utility must learn
to ignore. A second traverse sees the same world from a laterally shifted camera under other light.

Rendering is one `cv2.remap` per plane kind (facades, kerb objects) into a per-pixel geometry that is
computed once per lateral offset: each pixel's ray hits a plane at a known depth, picks a rip-map level
from its texture footprint (no aliasing far away), and fades into haze with distance. Facade textures
are drawn once per segment and assembled into tiles of the route as they are needed.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from statistics import NormalDist

import cv2
import numpy as np

from .errors import VprdbError

_LEFT, _RIGHT = 0, 1
_FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
)
_LETTERS = np.array(list("ABCDEFGHKLMNPRSTUVWXYZ0123456789&"))
_X_LEVELS = 7  # rip-map levels along the street (grazing views minify x far more than z)
_Z_LEVELS = 4
_PAD = 4  # transparent pixels between rip-map blocks, so bilinear lookups never bleed


@dataclass(frozen=True)
class StreetConfig:
    """The world and the camera; one seed fixes every texture and every distractor position."""

    seed: int = 0
    num_frames: int = 60
    step_m: float = 1.5
    width: int = 640
    height: int = 480
    distractor_every_m: float = 6.0
    start_m: float = 2.0  # x of frame 0
    hfov_deg: float = 70.0
    camera_height_m: float = 1.6
    facade_offset_m: float = 6.0  # lateral distance from the reference camera to each facade
    kerb_offset_m: float = 4.0  # lateral distance to the distractor line
    facade_height_m: float = 14.0  # tallest building; segments are 7 m .. this
    object_height_m: float = 6.0
    segment_width_m: tuple[float, float] = (6.0, 15.0)
    pixels_per_metre: int = 40
    far_m: float = 80.0  # haze is complete here
    tile_m: float = 48.0

    def __post_init__(self) -> None:
        if self.num_frames < 1 or self.step_m <= 0 or self.width < 16 or self.height < 16:
            raise VprdbError(f"bad StreetConfig: need frames >= 1, step > 0 and an image >= 16 px ({self})")
        if self.distractor_every_m <= 0 or self.kerb_offset_m >= self.facade_offset_m:
            raise VprdbError("bad StreetConfig: distractors need spacing > 0 and to stand before facades")


@dataclass(frozen=True)
class TraverseStyle:
    """How one traverse sees the street: camera offset and the light of that day."""

    lateral_shift_m: float = 0.0
    brightness: float = 1.0
    gamma: float = 1.0
    colour_cast: tuple[float, float, float] = (1.0, 1.0, 1.0)
    noise: float = 0.0  # std of Gaussian pixel noise, in grey levels
    yaw_jitter_deg: float = 0.0  # per-frame yaw drawn uniformly in +- this
    seed: int = 0
    blur: float = 0.0  # Gaussian sigma in pixels (0: none)


REFERENCE = TraverseStyle()
QUERY = TraverseStyle(
    lateral_shift_m=1.0,
    brightness=0.7,
    gamma=1.3,
    colour_cast=(0.9, 0.95, 1.1),
    noise=3.0,
    yaw_jitter_deg=1.5,
    seed=1,
)


@dataclass(frozen=True)
class DemoPaths:
    reference: Path
    query: Path
    ground_truth: Path


def _rng(*keys: int) -> np.random.Generator:
    return np.random.default_rng([int(k) & 0xFFFFFFFF for k in keys])


def _colour(rng: np.random.Generator, lo: int = 40, hi: int = 230) -> tuple[int, int, int]:
    return tuple(int(c) for c in rng.integers(lo, hi, 3))


# ---------------------------------------------------------------- textures (RGBA uint8, row 0 = top)


def _value_noise(rng: np.random.Generator, h: int, w: int, cells: tuple[int, ...]) -> np.ndarray:
    """Multi-octave value noise in about [-1, 1]: coarse blotches plus grain."""
    out = np.zeros((h, w), np.float32)
    for i, c in enumerate(cells):
        small = rng.random((max(2, h // c + 2), max(2, w // c + 2)), dtype=np.float32) * 2 - 1
        out += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC) / (i + 1)
    return out / sum(1 / (i + 1) for i in range(len(cells)))


def _wall(rng: np.random.Generator, h: int, w: int, ppm: int) -> np.ndarray:
    """A wall surface: bricks, stone blocks, tiles or plaster, each with jittered units and grain."""
    base = np.array(_colour(rng, 60, 220), np.float32)
    kind = rng.integers(4)
    yy, xx = np.arange(h)[:, None], np.arange(w)[None, :]
    if kind == 3:  # plaster: blotches, grain and hairline cracks
        shade = 1 + 0.25 * _value_noise(rng, h, w, (48, 12, 3)) + 0.12 * _value_noise(rng, h, w, (1,))
        img = base * shade[..., None]
        for _ in range(int(rng.integers(4, 12)) * max(1, w // ppm) // 4):
            steps = rng.normal(0, ppm / 6, (int(rng.integers(3, 8)), 2))
            pts = np.cumsum(steps, axis=0) + rng.random(2) * (w, h)
            cv2.polylines(img, [pts.astype(np.int32)], False, (base * 0.45).tolist(), 1, cv2.LINE_AA)
    else:
        uh, uw = [(0.08, 0.24), (0.35, 0.6), (0.2, 0.2)][kind]
        bh, bw = max(3, round(uh * ppm)), max(4, round(uw * ppm))
        row = yy // bh
        xo = xx + (row % 2) * (bw // 2) * (kind != 2)
        col = xo // bw
        jitter = rng.normal(0, 0.12, (h // bh + 1, (w + bw) // bw + 1)).astype(np.float32)
        shade = 1 + jitter[row, col] + 0.08 * _value_noise(rng, h, w, (6, 2))
        img = base * shade[..., None]
        mortar = ((yy % bh) < max(1, bh // 6)) | ((xo % bw) < max(1, bw // 12))
        img[mortar] = np.array(_colour(rng, 150, 230), np.float32) * 0.9
    dirt = 1 - 0.2 * np.clip(_value_noise(rng, h, w, (64,)), 0, 1)
    return np.clip(img * dirt[..., None], 0, 255).astype(np.uint8)


def _text(img: np.ndarray, rng: np.random.Generator, box: tuple[int, int, int, int], colour) -> None:
    """Random capital strings filling a box: text-like strokes, distinctive per sign."""
    x0, y0, x1, y1 = box
    lines = int(rng.integers(1, 4))
    lh = (y1 - y0) / lines
    for i in range(lines):
        s = "".join(rng.choice(_LETTERS, int(rng.integers(3, 10))))
        font = int(rng.choice(_FONTS))
        thick = int(rng.integers(1, 4))
        (tw, th), _ = cv2.getTextSize(s, font, 1.0, thick)
        scale = min((x1 - x0) * 0.9 / tw, lh * 0.7 / th)
        if scale <= 0.15:
            continue
        org = (x0 + int((x1 - x0) * 0.05), int(y0 + (i + 0.8) * lh))
        cv2.putText(img, s, org, font, scale, colour, max(1, int(thick * scale)), cv2.LINE_AA)


def _poster(img: np.ndarray, rng: np.random.Generator, box: tuple[int, int, int, int]) -> None:
    """A sign or poster: a framed panel with coloured blobs, stripes and text."""
    x0, y0, x1, y1 = box
    cv2.rectangle(img, (x0, y0), (x1, y1), (*_colour(rng), 255), -1)
    w, h = x1 - x0, y1 - y0
    for _ in range(int(rng.integers(3, 9))):
        c = (int(rng.integers(x0, x1)), int(rng.integers(y0, y1)))
        axes = (int(rng.integers(2, max(3, w // 3))), int(rng.integers(2, max(3, h // 3))))
        cv2.ellipse(
            img, c, axes, float(rng.uniform(0, 180)), 0, 360, (*_colour(rng, 0, 256), 255), -1, cv2.LINE_AA
        )
    if rng.random() < 0.5:
        for _ in range(int(rng.integers(2, 6))):
            p = [(int(rng.integers(x0, x1)), int(rng.integers(y0, y1))) for _ in range(2)]
            cv2.line(img, p[0], p[1], (*_colour(rng, 0, 256), 255), int(rng.integers(1, 5)), cv2.LINE_AA)
    ink = (255, 255, 255, 255) if rng.random() < 0.5 else (15, 15, 15, 255)
    _text(img, rng, (x0, y0 + h // 3, x1, y1), ink)
    cv2.rectangle(img, (x0, y0), (x1, y1), (*_colour(rng, 0, 90), 255), max(1, min(w, h) // 30))


def _window(img: np.ndarray, rng: np.random.Generator, box: tuple[int, int, int, int], frame, ppm: int):
    x0, y0, x1, y1 = box
    h = y1 - y0
    glass = np.array(_colour(rng, 20, 90), np.float32)
    grad = np.linspace(1.6, 0.7, h, dtype=np.float32)[:, None, None]
    pane = np.ascontiguousarray(np.clip(glass * grad, 0, 255).astype(np.uint8))
    for _ in range(int(rng.integers(1, 4))):  # reflections: a few bright diagonal streaks
        a = int(rng.integers(0, x1 - x0))
        cv2.line(pane, (a, h), (a + h // 2, 0), _colour(rng, 120, 256), int(rng.integers(1, 4)))
    img[y0:y1, x0:x1, :3] = pane
    if rng.random() < 0.6:  # curtains, half drawn
        cw = int((x1 - x0) * rng.uniform(0.2, 0.5))
        cc = (*_colour(rng, 80, 250), 255)
        cv2.rectangle(img, (x0, y0), (x0 + cw, y1), cc, -1)
        if rng.random() < 0.5:
            cv2.rectangle(img, (x1 - cw, y0), (x1, y1), cc, -1)
    if rng.random() < 0.3:  # something on the sill
        cv2.circle(img, (int(rng.integers(x0, x1)), y1 - h // 6), max(2, h // 8), (*_colour(rng), 255), -1)
    t = max(2, ppm // 12)
    cv2.rectangle(img, (x0, y0), (x1, y1), frame, t)
    cv2.line(img, ((x0 + x1) // 2, y0), ((x0 + x1) // 2, y1), frame, max(1, t // 2))
    if rng.random() < 0.5:
        cv2.line(img, (x0, y0 + h // 3), (x1, y0 + h // 3), frame, max(1, t // 2))
    cv2.rectangle(img, (x0 - t, y1), (x1 + t, y1 + 2 * t), frame, -1)  # sill


def _shop_front(img: np.ndarray, rng: np.random.Generator, y_sign: int, frame, ppm: int) -> None:
    """Ground floor: a lettered sign band, a door and display windows with posters."""
    h_max, w = img.shape[:2]
    band = y_sign + int(0.8 * ppm)
    paint = _colour(rng)
    cv2.rectangle(img, (0, y_sign), (w - 1, band), (*paint, 255), -1)
    ink = (15, 15, 15, 255) if sum(paint) > 380 else (250, 250, 240, 255)
    _text(img, rng, (int(0.05 * w), y_sign, int(0.95 * w), band), ink)
    door_w, door_h = int(rng.uniform(1.0, 1.6) * ppm), int(2.3 * ppm)
    door_x = int(rng.uniform(0.05, 0.8) * (w - door_w))
    door = (door_x, h_max - door_h), (door_x + door_w, h_max - 1)
    cv2.rectangle(img, *door, (*_colour(rng, 20, 160), 255), -1)
    cv2.rectangle(img, *door, frame, max(2, ppm // 10))
    knob = (door_x + int(door_w * 0.8), h_max - door_h // 2)
    cv2.circle(img, knob, max(2, ppm // 16), (230, 200, 60, 255), -1)
    y0, y1 = y_sign + int(1.0 * ppm), h_max - int(0.5 * ppm)
    for x0 in range(0, w, int(rng.uniform(2.5, 4.0) * ppm)):
        x1 = x0 + int(rng.uniform(1.5, 2.3) * ppm)
        if x1 >= w or (x1 > door_x - 4 and x0 < door_x + door_w + 4):
            continue
        _window(img, rng, (x0 + 4, y0, x1, y1), frame, ppm)
        if rng.random() < 0.6:
            _poster(img, rng, (x0 + 10, y0 + 8, x0 + 10 + int(0.7 * ppm), y0 + 8 + int(1.0 * ppm)))


def _upper_floors(img: np.ndarray, rng: np.random.Generator, top: int, y_sign: int, frame, ppm: int) -> None:
    """A window grid, floor by floor up to the roof line, and a few posters and plaques."""
    w = img.shape[1]
    floor = int(rng.uniform(2.8, 3.6) * ppm)
    pitch = int(rng.uniform(1.5, 2.6) * ppm)
    ww, wh = int(rng.uniform(0.5, 0.75) * pitch), int(rng.uniform(0.4, 0.6) * floor)
    margin = (w % pitch) // 2 + (pitch - ww) // 2
    y = y_sign - floor
    while y > top + int(0.4 * ppm):
        for x0 in range(margin, w - ww, pitch):
            _window(img, rng, (x0, y + (floor - wh) // 2, x0 + ww, y + (floor + wh) // 2), frame, ppm)
        cv2.line(img, (0, y), (w - 1, y), frame, max(1, ppm // 20))
        y -= floor
    for _ in range(int(rng.integers(1, 4))):
        pw, ph = int(rng.uniform(0.6, 1.6) * ppm), int(rng.uniform(0.8, 2.0) * ppm)
        px = int(rng.integers(0, max(1, w - pw)))
        py = int(rng.integers(max(top, y_sign - 2 * floor), max(top + 1, y_sign - ph)))
        _poster(img, rng, (px, py, px + pw, py + ph))


def _graffiti(img: np.ndarray, rng: np.random.Generator, box: tuple[int, int, int, int]) -> None:
    """Spray strokes and a tag: dense, unique high-frequency detail at street level."""
    x0, y0, x1, y1 = box
    for _ in range(int(rng.integers(2, 6))):
        n = int(rng.integers(4, 10))
        pts = np.stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)], axis=1).astype(np.int32)
        cv2.polylines(img, [pts], False, (*_colour(rng, 0, 256), 255), int(rng.integers(2, 6)), cv2.LINE_AA)
    _text(img, rng, box, (*_colour(rng, 0, 256), 255))


def _facade_segment(seed: int, side: int, index: int, w: int, h_max: int, ppm: int) -> np.ndarray:
    """One building front, w px wide, h_max px tall (transparent above its roof line)."""
    rng = _rng(seed, 11, side, index)
    img = np.zeros((h_max, w, 4), np.uint8)
    top = h_max - int(rng.uniform(0.5, 1.0) * h_max)
    img[top:, :, :3] = _wall(rng, h_max - top, w, ppm)
    img[top:, :, 3] = 255
    frame = (*_colour(rng, 0, 256), 255)
    y_sign = h_max - int(rng.uniform(3.4, 4.2) * ppm)
    _shop_front(img, rng, y_sign, frame, ppm)
    _upper_floors(img, rng, top, y_sign, frame, ppm)
    for _ in range(int(rng.integers(0, 3))):
        gx = int(rng.integers(0, max(1, w - 2 * ppm)))
        _graffiti(img, rng, (gx, h_max - int(1.4 * ppm), gx + int(rng.uniform(1.0, 2.0) * ppm), h_max - 4))
    pipe = int(rng.uniform(0.1, 0.9) * w)
    cv2.rectangle(img, (pipe, top), (pipe + max(3, ppm // 10), h_max - 1), (*_colour(rng, 40, 140), 255), -1)
    cornice = (*_colour(rng, 40, 200), 255)
    cv2.rectangle(img, (0, top), (w - 1, top + max(3, ppm // 4)), cornice, -1)
    cv2.line(img, (0, top), (0, h_max - 1), (30, 30, 30, 255), max(2, ppm // 12))  # gap to the neighbour
    return img


def _car(ppm: int, h_max: int) -> np.ndarray:
    w, h = int(4.2 * ppm), int(1.5 * ppm)
    img = np.zeros((h_max, w, 4), np.uint8)
    b, sill = h_max - int(0.25 * ppm), h_max - int(1.05 * ppm)
    body = (200, 30, 35, 255)
    cv2.rectangle(img, (0, sill), (w - 1, b), body, -1)
    roof = np.array([[0.9 * ppm, sill], [1.4 * ppm, h_max - h], [3.0 * ppm, h_max - h], [3.5 * ppm, sill]])
    cv2.fillPoly(img, [roof.astype(np.int32)], body, cv2.LINE_AA)
    for x0, x1 in ((1.5, 2.15), (2.3, 2.95)):
        cv2.rectangle(img, (int(x0 * ppm), h_max - h + 6), (int(x1 * ppm), sill - 2), (70, 90, 110, 255), -1)
    lamp = (int(0.1 * ppm), b - int(0.55 * ppm)), (int(0.4 * ppm), b - int(0.4 * ppm))
    cv2.rectangle(img, *lamp, (250, 240, 180, 255), -1)
    cv2.putText(
        img,
        "TAXI 42",
        (int(1.6 * ppm), b - int(0.25 * ppm)),
        cv2.FONT_HERSHEY_DUPLEX,
        ppm / 40,
        (255, 255, 255, 255),
        max(1, ppm // 20),
        cv2.LINE_AA,
    )
    for cx in (0.8, 3.4):
        c = (int(cx * ppm), b)
        cv2.circle(img, c, int(0.35 * ppm), (20, 20, 20, 255), -1, cv2.LINE_AA)
        cv2.circle(img, c, int(0.18 * ppm), (170, 170, 175, 255), -1, cv2.LINE_AA)
        for a in np.radians(np.arange(0, 360, 72)):
            spoke = (c[0] + int(0.17 * ppm * math.cos(a)), c[1] + int(0.17 * ppm * math.sin(a)))
            cv2.line(img, c, spoke, (60, 60, 60, 255), 2)
    return img


def _lamp_post(ppm: int, h_max: int) -> np.ndarray:
    w = int(1.0 * ppm)
    img = np.zeros((h_max, w, 4), np.uint8)
    m, pole = w // 2, (40, 50, 45, 255)
    cv2.rectangle(img, (m - 3, int(0.6 * ppm)), (m + 3, h_max - 1), pole, -1)
    cv2.rectangle(img, (m - 6, h_max - int(1.0 * ppm)), (m + 6, h_max - 1), pole, -1)
    cv2.ellipse(img, (m, int(0.6 * ppm)), (m - 2, int(0.25 * ppm)), 0, 180, 360, pole, -1)
    cv2.rectangle(img, (m - 8, int(0.6 * ppm)), (m + 8, int(0.8 * ppm)), (255, 240, 200, 255), -1)
    cv2.rectangle(img, (m - 12, int(2.5 * ppm)), (m + 12, int(3.3 * ppm)), (20, 70, 160, 255), -1)
    cv2.putText(img, "P", (m - 9, int(3.2 * ppm)), cv2.FONT_HERSHEY_DUPLEX, ppm / 50, (255, 255, 255, 255), 2)
    return img


def _tree(rng: np.random.Generator, ppm: int, h_max: int) -> np.ndarray:
    """A trunk and a crown of leaf blobs: rich texture, the same on every tree."""
    w = int(3.2 * ppm)
    img = np.zeros((h_max, w, 4), np.uint8)
    trunk = int(0.12 * ppm)
    cv2.rectangle(img, (w // 2 - trunk, int(3.0 * ppm)), (w // 2 + trunk, h_max - 1), (80, 55, 35, 255), -1)
    cy, r = int(2.4 * ppm), int(1.5 * ppm)
    for _ in range(900):
        a, d = rng.uniform(0, 2 * np.pi), r * np.sqrt(rng.random())
        c = (int(w / 2 + d * np.cos(a)), int(cy + 0.9 * d * np.sin(a)))
        g = int(rng.integers(60, 200))
        axes = (int(rng.integers(3, 8)), int(rng.integers(2, 5)))
        leaf = (g // 3, g, g // 4, 255)
        cv2.ellipse(img, c, axes, float(rng.uniform(0, 180)), 0, 360, leaf, -1, cv2.LINE_AA)
    return img


def _bus_stop(ppm: int, h_max: int) -> np.ndarray:
    w = int(0.9 * ppm)
    img = np.zeros((h_max, w, 4), np.uint8)
    m, top = w // 2, int(1.6 * ppm)
    cv2.rectangle(img, (m - 2, top), (m + 2, h_max - 1), (150, 150, 150, 255), -1)
    cv2.circle(img, (m, top), m - 1, (240, 200, 0, 255), -1, cv2.LINE_AA)
    cv2.circle(img, (m, top), m - 5, (20, 120, 40, 255), -1, cv2.LINE_AA)
    cv2.putText(img, "H", (m - 10, int(1.75 * ppm)), cv2.FONT_HERSHEY_DUPLEX, ppm / 45, (240, 200, 0, 255), 2)
    cv2.rectangle(img, (m - 14, int(2.3 * ppm)), (m + 14, int(3.0 * ppm)), (250, 250, 250, 255), -1)
    for i in range(4):  # the timetable
        y = int((2.4 + 0.15 * i) * ppm)
        cv2.line(img, (m - 10, y), (m + 10 - 4 * i, y), (0, 0, 0, 255), 1)
    return img


def _distractors(seed: int, ppm: int, h_max: int) -> list[np.ndarray]:
    """The repeated kerb objects, identical wherever they stand: car, lamp post, tree, bus-stop sign."""
    tree = _tree(_rng(seed, 23), ppm, h_max)
    return [_car(ppm, h_max), _lamp_post(ppm, h_max), tree, _bus_stop(ppm, h_max)]


def landmark_patch(seed: int = 7, size: int = 96) -> np.ndarray:
    """A distinctive RGB patch (checkers, blobs, strokes, text) for the paper's landmark case study."""
    rng = _rng(seed, 31)
    img = np.zeros((size, size, 4), np.uint8)
    cells = 6
    for i in range(cells):
        for j in range(cells):
            c = (255, 255, 255, 255) if (i + j) % 2 else (0, 0, 0, 255)
            s = size // cells
            cv2.rectangle(img, (j * s, i * s), ((j + 1) * s, (i + 1) * s), c, -1)
    _poster(img, rng, (size // 6, size // 6, size - size // 6, size - size // 6))
    return np.ascontiguousarray(img[..., :3])


def insert_landmark(image: np.ndarray, patch: np.ndarray, xy: tuple[int, int]) -> np.ndarray:
    """A copy of `image` with `patch` pasted, top-left corner at xy = (x, y), clipped to the frame."""
    out = image.copy()
    x, y = xy
    h, w = patch.shape[:2]
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, image.shape[1]), min(y + h, image.shape[0])
    if x1 > x0 and y1 > y0:
        out[y0:y1, x0:x1] = patch[y0 - y : y1 - y, x0 - x : x1 - x]
    return out


# ---------------------------------------------------------------- geometry and rip-maps


def _ripmap(strips: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (x level, z level) reductions of each side's strip in one atlas.

    Returns the atlas, the x offset of each x level (columns) and the y offset of each (side, z level).
    """
    h0, w0 = strips[0].shape[:2]
    widths = [w0 >> lx for lx in range(_X_LEVELS)]
    heights = [h0 >> lz for lz in range(_Z_LEVELS)]
    xoff = np.cumsum([0] + [w + _PAD for w in widths])[:-1]
    yoff_side = np.cumsum([0] + [h + _PAD for h in heights])
    atlas = np.zeros((len(strips) * yoff_side[-1], xoff[-1] + widths[-1] + _PAD, 4), np.uint8)
    yoff = np.zeros((len(strips), _Z_LEVELS), np.int64)
    for s, strip in enumerate(strips):
        rows = strip
        for lz, h in enumerate(heights):  # each level halves the one before: cheap and exact box filters
            yoff[s, lz] = s * yoff_side[-1] + yoff_side[lz]
            rows = rows if lz == 0 else cv2.resize(rows, (w0, h), interpolation=cv2.INTER_AREA)
            block = rows
            for lx, w in enumerate(widths):
                block = block if lx == 0 else cv2.resize(block, (w, h), interpolation=cv2.INTER_AREA)
                atlas[yoff[s, lz] : yoff[s, lz] + h, xoff[lx] : xoff[lx] + w] = block
    return atlas, xoff.astype(np.float32), yoff.astype(np.float32)


@dataclass
class _PlaneMaps:
    """Per-pixel lookups into one atlas, for a camera at x = 0; a frame only adds its x shift."""

    base_x: np.ndarray  # (H, W) float32 atlas column at x shift 0 (-1e4 where no plane is hit)
    scale_x: np.ndarray  # (H, W) float32 2**-lx: atlas columns per level-0 pixel of shift
    map_y: np.ndarray  # (H, W) float32 atlas row
    visibility: np.ndarray  # (H, W) float32 1 - haze, 0 where no plane is hit


def _plane_maps(
    rays: np.ndarray,
    cam_y: float,
    cam_h: float,
    offsets: tuple[float, float],
    height_m: float,
    ppm: int,
    xoff: np.ndarray,
    yoff: np.ndarray,
    far_m: float,
) -> _PlaneMaps:
    """Intersect every pixel's ray with the left (y = +offset) and right (y = -offset) vertical planes."""
    dx, dy, dz = rays
    left = dy > 0
    lateral = np.where(left, offsets[0] - cam_y, -offsets[1] - cam_y)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(np.abs(dy) > 1e-9, lateral / dy, np.inf)
    x = t * dx
    z = cam_h + t * dz
    valid = np.isfinite(t) & (t > 0) & (x < far_m) & (z >= 0) & (z <= height_m)
    tx = np.where(valid, x * ppm, 0).astype(np.float32)
    tz = np.where(valid, (height_m - z) * ppm, 0).astype(np.float32)

    def footprint(a: np.ndarray) -> np.ndarray:
        gu = np.abs(np.diff(a, axis=1, append=a[:, -1:]))
        gv = np.abs(np.diff(a, axis=0, append=a[-1:, :]))
        return np.maximum(gu, gv)

    fx, fz = footprint(tx), footprint(tz)
    lx = np.clip(np.round(np.log2(np.maximum(fx, 1e-6))), 0, _X_LEVELS - 1).astype(np.int64)
    lz = np.clip(np.round(np.log2(np.maximum(fz, 1e-6))), 0, _Z_LEVELS - 1).astype(np.int64)
    sx, sz = (0.5**lx).astype(np.float32), (0.5**lz).astype(np.float32)
    side = np.where(left, _LEFT, _RIGHT)
    base_x = np.where(valid, xoff[lx] + tx * sx - 0.5, -1e4).astype(np.float32)
    map_y = np.where(valid, yoff[side, lz] + tz * sz - 0.5, -1e4).astype(np.float32)
    haze = np.clip(np.hypot(x, lateral) / far_m, 0, 1) ** 1.5
    vis = np.where(valid, 1 - haze, 0).astype(np.float32)
    return _PlaneMaps(base_x, sx, map_y, vis)


@dataclass
class _Geometry:
    facades: _PlaneMaps
    kerb: _PlaneMaps
    background: np.ndarray  # (H, W, 3) float32 sky and ground gradients
    margin: tuple[int, int]  # canvas margin (x, y) that a yaw warp may bring into view
    focal: float


@dataclass
class _Tile:
    x0_m: float
    facades: np.ndarray
    facade_offsets: tuple[np.ndarray, np.ndarray]
    kerb: np.ndarray
    kerb_offsets: tuple[np.ndarray, np.ndarray]


class Street:
    """One seeded street; `render(i, style)` is frame i of a traverse seen in `style`."""

    def __init__(self, config: StreetConfig = StreetConfig()):
        self.config = config
        c = config
        self.focal = c.width / 2 / math.tan(math.radians(c.hfov_deg) / 2)
        end_m = c.start_m + c.num_frames * c.step_m + c.tile_m + c.far_m + 2
        self._segments = [self._layout(side, end_m) for side in (_LEFT, _RIGHT)]
        ppm = c.pixels_per_metre
        self._objects = _distractors(c.seed, ppm, round(c.object_height_m * ppm))
        self._geometry: dict[tuple[float, int, int], _Geometry] = {}
        self._tile = lru_cache(maxsize=2)(self._make_tile)
        self._segment = lru_cache(maxsize=64)(self._make_segment)

    def position(self, frame_index: int, style: TraverseStyle = REFERENCE) -> tuple[float, float]:
        """Metres along the street and lateral offset of the camera for that frame."""
        self._check(frame_index)
        return self.config.start_m + frame_index * self.config.step_m, style.lateral_shift_m

    def render(self, frame_index: int, style: TraverseStyle = REFERENCE) -> np.ndarray:
        """Frame `frame_index` of a traverse in `style`: (H, W, 3) RGB uint8, the same bytes every time."""
        c = self.config
        x_m, cam_y = self.position(frame_index, style)
        rng = _rng(style.seed, 41, frame_index)
        yaw = float(rng.uniform(-1, 1)) * style.yaw_jitter_deg
        geo = self._geometry_for(cam_y, style.yaw_jitter_deg)
        tile = self._tile(int((x_m - c.start_m) // c.tile_m))
        shift = (x_m - tile.x0_m) * c.pixels_per_metre
        out = geo.background
        for atlas, maps in ((tile.facades, geo.facades), (tile.kerb, geo.kerb)):
            mx = maps.base_x + np.float32(shift) * maps.scale_x
            rgba = cv2.remap(atlas, mx, maps.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            w = rgba[..., 3] * (maps.visibility / 255)
            out = cv2.blendLinear(rgba[..., :3].astype(np.float32), out, w, 1 - w)
        image = self._view(out, geo, yaw)
        return _light(image, style, rng)

    # -- internals

    def _check(self, frame_index: int) -> None:
        if not 0 <= frame_index < self.config.num_frames:
            raise VprdbError(f"frame {frame_index} is outside the street (0..{self.config.num_frames - 1})")

    def _layout(self, side: int, end_m: float) -> list[tuple[int, int]]:
        """Segment boundaries in level-0 pixels along one side of the street."""
        rng = _rng(self.config.seed, 3, side)
        ppm, lo, hi = self.config.pixels_per_metre, *self.config.segment_width_m
        edges, x = [], -int(rng.uniform(0, hi) * ppm)
        while x < end_m * ppm:
            w = int(rng.uniform(lo, hi) * ppm)
            edges.append((x, x + w))
            x += w
        return edges

    def _make_segment(self, side: int, index: int) -> np.ndarray:
        a, b = self._segments[side][index]
        c = self.config
        seg = _facade_segment(
            c.seed, side, index, b - a, round(c.facade_height_m * c.pixels_per_metre), c.pixels_per_metre
        )
        return np.ascontiguousarray(seg[:, ::-1]) if side == _RIGHT else seg  # x runs right to left there

    def _facade_strip(self, side: int, x0: int, width: int) -> np.ndarray:
        c = self.config
        strip = np.zeros((round(c.facade_height_m * c.pixels_per_metre), width, 4), np.uint8)
        for i, (a, b) in enumerate(self._segments[side]):
            if b <= x0 or a >= x0 + width:
                continue
            seg = self._segment(side, i)
            lo, hi = max(a, x0), min(b, x0 + width)
            strip[:, lo - x0 : hi - x0] = seg[:, lo - a : hi - a]
        return strip

    def _kerb_strip(self, side: int, x0: int, width: int) -> np.ndarray:
        c = self.config
        ppm = c.pixels_per_metre
        strip = np.zeros((round(c.object_height_m * ppm), width, 4), np.uint8)
        every = c.distractor_every_m * ppm
        phase = every / 2 * side
        first = math.floor((x0 - phase) / every) - 1
        k = first
        while (pos := phase + k * every) < x0 + width:
            obj = self._objects[(k + side) % len(self._objects)]
            obj = obj[:, ::-1] if side == _RIGHT else obj
            a = round(pos) - obj.shape[1] // 2
            lo, hi = max(a, x0), min(a + obj.shape[1], x0 + width)
            if hi > lo:
                src = obj[:, lo - a : hi - a]
                dst = strip[:, lo - x0 : hi - x0]
                np.copyto(dst, src, where=src[..., 3:] > 0)
            k += 1
        return strip

    def _make_tile(self, index: int) -> _Tile:
        c = self.config
        ppm = c.pixels_per_metre
        x0_m = c.start_m + index * c.tile_m
        x0 = round(x0_m * ppm)
        align = 1 << (_X_LEVELS - 1)
        width = -(-round((c.tile_m + c.far_m + 2) * ppm) // align) * align
        facades, foff, fyoff = _ripmap([self._facade_strip(s, x0, width) for s in (_LEFT, _RIGHT)])
        kerb, koff, kyoff = _ripmap([self._kerb_strip(s, x0, width) for s in (_LEFT, _RIGHT)])
        return _Tile(x0 / ppm, facades, (foff, fyoff), kerb, (koff, kyoff))

    def _geometry_for(self, cam_y: float, yaw_range_deg: float) -> _Geometry:
        c = self.config
        mx = math.ceil(self.focal * math.tan(math.radians(yaw_range_deg))) + 2 if yaw_range_deg else 0
        tilt = math.tan(math.radians(yaw_range_deg)) * c.width / 2 / self.focal  # corners move vertically too
        my = math.ceil(c.height / 2 * tilt) + 2 if yaw_range_deg else 0
        key = (cam_y, mx, my)
        if key not in self._geometry:
            tile0 = self._tile(0)
            h, w = c.height + 2 * my, c.width + 2 * mx
            v, u = np.mgrid[0:h, 0:w].astype(np.float64)
            rays = (np.ones_like(u), -(u - (w - 1) / 2) / self.focal, -(v - (h - 1) / 2) / self.focal)
            ppm = c.pixels_per_metre
            facades = _plane_maps(
                rays,
                cam_y,
                c.camera_height_m,
                (c.facade_offset_m, c.facade_offset_m),
                c.facade_height_m,
                ppm,
                *tile0.facade_offsets,
                c.far_m,
            )
            kerb = _plane_maps(
                rays,
                cam_y,
                c.camera_height_m,
                (c.kerb_offset_m, c.kerb_offset_m),
                c.object_height_m,
                ppm,
                *tile0.kerb_offsets,
                c.far_m,
            )
            self._geometry[key] = _Geometry(facades, kerb, _background(h, w), (mx, my), self.focal)
        return self._geometry[key]

    def _view(self, canvas: np.ndarray, geo: _Geometry, yaw_deg: float) -> np.ndarray:
        """Crop the canvas to the frame, turning the camera by `yaw_deg` (a pure rotation: a homography)."""
        c = self.config
        mx, my = geo.margin
        if not (mx or my):
            return np.clip(canvas, 0, 255).astype(np.uint8)
        k_in = _intrinsics(geo.focal, c.width + 2 * mx, c.height + 2 * my)
        k_out = _intrinsics(geo.focal, c.width, c.height)
        a = math.radians(yaw_deg)
        rot = np.array([[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]])
        homography = k_out @ rot @ np.linalg.inv(k_in)
        out = cv2.warpPerspective(
            canvas, homography, (c.width, c.height), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        return np.clip(out, 0, 255).astype(np.uint8)


def _intrinsics(focal: float, w: int, h: int) -> np.ndarray:
    return np.array([[focal, 0, (w - 1) / 2], [0, focal, (h - 1) / 2], [0, 0, 1]])


def _background(h: int, w: int) -> np.ndarray:
    """Sky above the horizon, road below, both fading into the haze colour at the horizon."""
    t = np.abs(np.arange(h, dtype=np.float32) - (h - 1) / 2) / (h / 2)
    haze = np.array([200, 205, 210], np.float32)
    sky = np.array([90, 140, 215], np.float32)
    road = np.array([70, 70, 75], np.float32)
    top = haze + (sky - haze) * np.sqrt(t)[:, None]
    bottom = haze + (road - haze) * np.sqrt(t)[:, None]
    col = np.where((np.arange(h) < h / 2)[:, None], top, bottom)
    return np.ascontiguousarray(np.broadcast_to(col[:, None, :], (h, w, 3)))


def _light(image: np.ndarray, style: TraverseStyle, rng: np.random.Generator) -> np.ndarray:
    """The day's light: brightness, gamma and colour cast as one lookup table, then blur and noise."""
    if (style.brightness, style.gamma, tuple(style.colour_cast)) != (1.0, 1.0, (1.0, 1.0, 1.0)):
        levels = (np.arange(256, dtype=np.float64) / 255) ** style.gamma
        lut = np.stack([levels * style.brightness * c * 255 for c in style.colour_cast], axis=-1)
        image = cv2.LUT(image, np.clip(lut, 0, 255).astype(np.uint8).reshape(256, 1, 3))
    if style.blur > 0:
        image = cv2.GaussianBlur(image, (0, 0), style.blur)
    if style.noise > 0:  # Gaussian noise drawn as random bytes through its inverse CDF: 5x cheaper
        lut = np.array([NormalDist(0, style.noise).inv_cdf((k + 0.5) / 256) for k in range(256)])
        noise = np.round(lut).astype(np.int16)[rng.integers(0, 256, image.shape, dtype=np.uint8)]
        image = np.clip(image + noise, 0, 255).astype(np.uint8)
    return image


def render_traverse(street: Street, style: TraverseStyle) -> Iterator[tuple[int, np.ndarray]]:
    """Every frame of the street in `style`, in order, as (index, RGB uint8 image)."""
    for i in range(street.config.num_frames):
        yield i, street.render(i, style)


def frame_name(index: int) -> str:
    return f"frame_{index:04d}.jpg"


def write_traverse(street: Street, style: TraverseStyle, folder: Path, name: str) -> Path:
    """Write a traverse as folder/name/frame_0000.jpg ... (JPEG q=95) and positions.csv (path,x,y in metres).

    `path` is the file name relative to the CSV's folder. Returns folder/name.
    """
    out = Path(folder) / name
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, image in render_traverse(street, style):
        path = out / frame_name(i)
        if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95]):
            raise VprdbError(f"{path}: cannot write the image")
        x, y = street.position(i, style)
        rows.append((path.name, f"{x:.3f}", f"{y:.3f}"))
    with open(out / "positions.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(("path", "x", "y"))
        writer.writerows(rows)
    return out


def write_demo(folder: Path, config: StreetConfig = StreetConfig()) -> DemoPaths:
    """The embedded demo: folder/reference, folder/query (same route, shifted camera, other light) and
    folder/ground_truth.csv (query_image, reference_index: query frame i shows reference place i)."""
    folder = Path(folder)
    street = Street(config)
    reference = write_traverse(street, REFERENCE, folder, "reference")
    query = write_traverse(street, QUERY, folder, "query")
    gt = folder / "ground_truth.csv"
    with open(gt, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(("query_image", "reference_index"))
        writer.writerows((frame_name(i), i) for i in range(config.num_frames))
    return DemoPaths(reference, query, gt)
