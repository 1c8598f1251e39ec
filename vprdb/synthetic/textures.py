"""Facade textures (RGBA uint8, row 0 = top): building fronts made of walls, windows, shop fronts, posters.

Each segment is drawn from its own seed, so places far apart look different to a global descriptor while
each place keeps repeatable high-frequency detail (text strokes, grain, graffiti) for local features.
"""

from __future__ import annotations

import cv2
import numpy as np

from .config import random_colour, seeded_rng

_FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_PLAIN,
)
_LETTERS = np.array(list("ABCDEFGHKLMNPRSTUVWXYZ0123456789&"))


def _value_noise(rng: np.random.Generator, h: int, w: int, cells: tuple[int, ...]) -> np.ndarray:
    """Multi-octave value noise in about [-1, 1]: coarse blotches plus grain."""
    out = np.zeros((h, w), np.float32)
    for i, c in enumerate(cells):
        small = rng.random((max(2, h // c + 2), max(2, w // c + 2)), dtype=np.float32) * 2 - 1
        out += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC) / (i + 1)
    return out / sum(1 / (i + 1) for i in range(len(cells)))


def _wall(rng: np.random.Generator, h: int, w: int, ppm: int) -> np.ndarray:
    """A wall surface: bricks, stone blocks, tiles or plaster, each with jittered units and grain."""
    base = np.array(random_colour(rng, 60, 220), np.float32)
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
        img[mortar] = np.array(random_colour(rng, 150, 230), np.float32) * 0.9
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


def draw_poster(img: np.ndarray, rng: np.random.Generator, box: tuple[int, int, int, int]) -> None:
    """A sign or poster: a framed panel with coloured blobs, stripes and text."""
    x0, y0, x1, y1 = box
    cv2.rectangle(img, (x0, y0), (x1, y1), (*random_colour(rng), 255), -1)
    w, h = x1 - x0, y1 - y0
    for _ in range(int(rng.integers(3, 9))):
        c = (int(rng.integers(x0, x1)), int(rng.integers(y0, y1)))
        axes = (int(rng.integers(2, max(3, w // 3))), int(rng.integers(2, max(3, h // 3))))
        cv2.ellipse(
            img,
            c,
            axes,
            float(rng.uniform(0, 180)),
            0,
            360,
            (*random_colour(rng, 0, 256), 255),
            -1,
            cv2.LINE_AA,
        )
    if rng.random() < 0.5:
        for _ in range(int(rng.integers(2, 6))):
            p = [(int(rng.integers(x0, x1)), int(rng.integers(y0, y1))) for _ in range(2)]
            cv2.line(
                img, p[0], p[1], (*random_colour(rng, 0, 256), 255), int(rng.integers(1, 5)), cv2.LINE_AA
            )
    ink = (255, 255, 255, 255) if rng.random() < 0.5 else (15, 15, 15, 255)
    _text(img, rng, (x0, y0 + h // 3, x1, y1), ink)
    cv2.rectangle(img, (x0, y0), (x1, y1), (*random_colour(rng, 0, 90), 255), max(1, min(w, h) // 30))


def _window(img: np.ndarray, rng: np.random.Generator, box: tuple[int, int, int, int], frame, ppm: int):
    x0, y0, x1, y1 = box
    h = y1 - y0
    glass = np.array(random_colour(rng, 20, 90), np.float32)
    grad = np.linspace(1.6, 0.7, h, dtype=np.float32)[:, None, None]
    pane = np.ascontiguousarray(np.clip(glass * grad, 0, 255).astype(np.uint8))
    for _ in range(int(rng.integers(1, 4))):  # reflections: a few bright diagonal streaks
        a = int(rng.integers(0, x1 - x0))
        cv2.line(pane, (a, h), (a + h // 2, 0), random_colour(rng, 120, 256), int(rng.integers(1, 4)))
    img[y0:y1, x0:x1, :3] = pane
    if rng.random() < 0.6:  # curtains, half drawn
        cw = int((x1 - x0) * rng.uniform(0.2, 0.5))
        cc = (*random_colour(rng, 80, 250), 255)
        cv2.rectangle(img, (x0, y0), (x0 + cw, y1), cc, -1)
        if rng.random() < 0.5:
            cv2.rectangle(img, (x1 - cw, y0), (x1, y1), cc, -1)
    if rng.random() < 0.3:  # something on the sill
        cv2.circle(
            img, (int(rng.integers(x0, x1)), y1 - h // 6), max(2, h // 8), (*random_colour(rng), 255), -1
        )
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
    paint = random_colour(rng)
    cv2.rectangle(img, (0, y_sign), (w - 1, band), (*paint, 255), -1)
    ink = (15, 15, 15, 255) if sum(paint) > 380 else (250, 250, 240, 255)
    _text(img, rng, (int(0.05 * w), y_sign, int(0.95 * w), band), ink)
    door_w, door_h = int(rng.uniform(1.0, 1.6) * ppm), int(2.3 * ppm)
    door_x = int(rng.uniform(0.05, 0.8) * (w - door_w))
    door = (door_x, h_max - door_h), (door_x + door_w, h_max - 1)
    cv2.rectangle(img, *door, (*random_colour(rng, 20, 160), 255), -1)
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
            draw_poster(img, rng, (x0 + 10, y0 + 8, x0 + 10 + int(0.7 * ppm), y0 + 8 + int(1.0 * ppm)))


def _upper_floors(
    img: np.ndarray,
    look: np.random.Generator,
    own: np.random.Generator,
    top: int,
    y_sign: int,
    frame,
    ppm: int,
) -> None:
    """A window grid floor by floor up to the roof line (drawn from `look`), then a few posters and
    plaques (drawn from `own`)."""
    w = img.shape[1]
    floor = int(look.uniform(2.8, 3.6) * ppm)
    pitch = int(look.uniform(1.5, 2.6) * ppm)
    ww, wh = int(look.uniform(0.5, 0.75) * pitch), int(look.uniform(0.4, 0.6) * floor)
    margin = (w % pitch) // 2 + (pitch - ww) // 2
    y = y_sign - floor
    while y > top + int(0.4 * ppm):
        for x0 in range(margin, w - ww, pitch):
            _window(img, look, (x0, y + (floor - wh) // 2, x0 + ww, y + (floor + wh) // 2), frame, ppm)
        cv2.line(img, (0, y), (w - 1, y), frame, max(1, ppm // 20))
        y -= floor
    for _ in range(int(own.integers(1, 4))):
        pw, ph = int(own.uniform(0.6, 1.6) * ppm), int(own.uniform(0.8, 2.0) * ppm)
        px = int(own.integers(0, max(1, w - pw)))
        py = int(own.integers(max(top, y_sign - 2 * floor), max(top + 1, y_sign - ph)))
        draw_poster(img, own, (px, py, px + pw, py + ph))


def _graffiti(img: np.ndarray, rng: np.random.Generator, box: tuple[int, int, int, int]) -> None:
    """Spray strokes and a tag: dense, unique high-frequency detail at street level."""
    x0, y0, x1, y1 = box
    for _ in range(int(rng.integers(2, 6))):
        n = int(rng.integers(4, 10))
        pts = np.stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)], axis=1).astype(np.int32)
        cv2.polylines(
            img, [pts], False, (*random_colour(rng, 0, 256), 255), int(rng.integers(2, 6)), cv2.LINE_AA
        )
    _text(img, rng, box, (*random_colour(rng, 0, 256), 255))


def facade_segment(
    seed: int, side: int, index: int, w: int, h_max: int, ppm: int, design: int | None = None
) -> np.ndarray:
    """One building front, w px wide, h_max px tall (transparent above its roof line).

    With a `design`, the walls, window grid, roof line and colours are that design's, shared by every
    front of it; the shop front, posters and graffiti stay this front's own.
    """
    own = seeded_rng(seed, 11, side, index)
    look = own if design is None else seeded_rng(seed, 13, design)
    img = np.zeros((h_max, w, 4), np.uint8)
    top = h_max - int(look.uniform(0.5, 1.0) * h_max)
    img[top:, :, :3] = _wall(look, h_max - top, w, ppm)
    img[top:, :, 3] = 255
    frame = (*random_colour(look, 0, 256), 255)
    y_sign = h_max - int(look.uniform(3.4, 4.2) * ppm)
    _shop_front(img, own, y_sign, frame, ppm)
    _upper_floors(img, look, own, top, y_sign, frame, ppm)
    for _ in range(int(own.integers(0, 3))):
        gx = int(own.integers(0, max(1, w - 2 * ppm)))
        _graffiti(img, own, (gx, h_max - int(1.4 * ppm), gx + int(own.uniform(1.0, 2.0) * ppm), h_max - 4))
    pipe = int(look.uniform(0.1, 0.9) * w)
    cv2.rectangle(
        img, (pipe, top), (pipe + max(3, ppm // 10), h_max - 1), (*random_colour(look, 40, 140), 255), -1
    )
    cornice = (*random_colour(look, 40, 200), 255)
    cv2.rectangle(img, (0, top), (w - 1, top + max(3, ppm // 4)), cornice, -1)
    cv2.line(img, (0, top), (0, h_max - 1), (30, 30, 30, 255), max(2, ppm // 12))  # gap to the neighbour
    return img


def _tiling(
    rng: np.random.Generator, y: np.ndarray, x: np.ndarray, size: tuple[float, float], stagger: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Stones of `size` = (along, across) metres laid over rows y and columns x (metres): each stone's
    shade (about 1) and the joints between them, with every other row shifted half a stone if `stagger`."""
    along, across = size
    row = np.floor(y / across).astype(np.int64)
    shifted = x[None, :] + (row[:, None] % 2) * (along / 2) * stagger
    col = np.floor(shifted / along).astype(np.int64)
    shades = rng.normal(1, 0.12, (row.max() - row.min() + 1, col.max() - col.min() + 1)).astype(np.float32)
    shade = shades[row[:, None] - row.min(), col - col.min()]
    joints = ((y / across) % 1 < 0.12)[:, None] | ((shifted / along) % 1 < 0.08)
    return shade, joints


def ground_texture(seed: int, period_m: float, half_width_m: float, kerb_m: float, ppm: int) -> np.ndarray:
    """One period of the ground (RGBA, row 0 = the left facade's foot, column 0 = x 0 mod the period):
    a road of granite setts with lane marks and a drain cover, kerb stones, pavements of slabs.

    Every place shows the same ground at the same phase of the period: texture common to the whole route.
    """
    rng = seeded_rng(seed, 19)
    w, h = round(period_m * ppm), round(2 * half_width_m * ppm)
    y = half_width_m - (np.arange(h) + 0.5) / ppm  # metres left of the axis, per row
    x = (np.arange(w) + 0.5) / ppm
    fit = period_m / np.maximum(1, np.round(period_m / np.array([0.24, 0.75, 1.5])))  # stones tile the period
    road = np.abs(y) < kerb_m - 0.15
    kerb = ~road & (np.abs(y) < kerb_m + 0.15)
    grain = 1 + 0.12 * _value_noise(rng, h, w, (6, 1))[..., None]
    img = np.zeros((h, w, 4), np.float32)
    for mask, size, stagger, lo, hi in (
        (road, (fit[0], 0.12), True, 60, 110),
        (~(road | kerb), (fit[1], 0.75), False, 120, 190),
        (kerb, (fit[2], 0.3), False, 150, 210),
    ):
        shade, joints = _tiling(rng, y[mask], x, size, stagger)
        colour = np.array(random_colour(rng, lo, hi), np.float32)
        img[mask, :, :3] = colour * (shade * np.where(joints, 0.55, 1.0))[..., None] * grain[mask]
    white = np.array([225, 225, 215], np.float32)
    centre = (np.abs(y) < 0.06)[:, None] & (x < period_m / 2)[None, :]  # dashes, half the period
    edges = (np.abs(np.abs(y) - (kerb_m - 0.45)) < 0.06)[:, None] & np.ones(w, bool)[None, :]
    img[centre | edges, :3] = white * grain[centre | edges]
    cover = (int(rng.uniform(0.2, 0.8) * w), int((half_width_m - rng.choice([-1, 1]) * 2.0) * ppm))
    half = int(0.3 * ppm)
    cv2.rectangle(
        img, (cover[0] - half, cover[1] - half), (cover[0] + half, cover[1] + half), (45, 45, 50, 0), -1
    )
    for k in range(-3, 4):  # the drain cover's bars
        bar = cover[1] + int(k * 0.08 * ppm)
        cv2.line(img, (cover[0] - half, bar), (cover[0] + half, bar), (110, 110, 115, 0), 2)
    img[..., 3] = 255
    return np.clip(img, 0, 255).astype(np.uint8)
