"""Street objects: the repeated kerb distractors (car, lamp post, tree, bus-stop sign), the passers-by of
one traverse, and the pasted landmark.

The distractors are identical every few metres, which is what environment-specific utility must learn to
ignore; passers-by (pedestrians, vehicles) are new in every frame, occluding the street and adding
clutter that matches nothing; the landmark is one distinctive patch that the case study pastes into frames.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .config import random_colour, seeded_rng
from .textures import draw_poster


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


def distractors(seed: int, ppm: int, h_max: int) -> list[np.ndarray]:
    """The repeated kerb objects, identical wherever they stand: car, lamp post, tree, bus-stop sign."""
    tree = _tree(seeded_rng(seed, 23), ppm, h_max)
    return [_car(ppm, h_max), _lamp_post(ppm, h_max), tree, _bus_stop(ppm, h_max)]


def landmark_patch(seed: int = 7, size: int = 96) -> np.ndarray:
    """A distinctive RGB patch (checkers, blobs, strokes, text) for the paper's landmark case study."""
    rng = seeded_rng(seed, 31)
    img = np.zeros((size, size, 4), np.uint8)
    cells = 6
    for i in range(cells):
        for j in range(cells):
            c = (255, 255, 255, 255) if (i + j) % 2 else (0, 0, 0, 255)
            s = size // cells
            cv2.rectangle(img, (j * s, i * s), ((j + 1) * s, (i + 1) * s), c, -1)
    draw_poster(img, rng, (size // 6, size // 6, size - size // 6, size - size // 6))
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


def _person(img: np.ndarray, rng: np.random.Generator, foot: tuple[float, float], ppm: float) -> None:
    """A pedestrian seen at `ppm` pixels per metre, feet at `foot` = (u, v)."""
    u, v = foot
    coat, legs = random_colour(rng, 10, 220), random_colour(rng, 10, 120)

    def pt(x: float, z: float) -> tuple[int, int]:
        return round(u + x * ppm), round(v - z * ppm)

    stride = float(rng.uniform(-0.25, 0.25))
    for dx in (-stride, stride):
        cv2.line(img, pt(-0.05, 0.85), pt(-0.05 + dx, 0.0), legs, max(1, round(0.12 * ppm)), cv2.LINE_AA)
    torso = np.array([pt(-0.22, 0.8), pt(0.22, 0.8), pt(0.18, 1.45), pt(-0.18, 1.45)])
    cv2.fillConvexPoly(img, torso, coat, cv2.LINE_AA)
    for side in (-1, 1):
        hand = pt(side * (0.28 + 0.1 * rng.random()), 0.85 + 0.2 * rng.random())
        cv2.line(img, pt(side * 0.18, 1.4), hand, coat, max(1, round(0.08 * ppm)), cv2.LINE_AA)
    skin = random_colour(rng, 90, 230)
    cv2.circle(img, pt(0, 1.58), max(1, round(0.11 * ppm)), skin, -1, cv2.LINE_AA)
    if rng.random() < 0.5:  # a bag or a rucksack
        cv2.rectangle(img, pt(0.2, 1.0), pt(0.42, 1.3), random_colour(rng, 10, 200), -1)


def _vehicle(img: np.ndarray, rng: np.random.Generator, foot: tuple[float, float], ppm: float) -> None:
    """A car, van or bus seen from behind or in front, `ppm` pixels per metre, wheels' base at `foot`."""
    u, v = foot
    width, height = float(rng.uniform(1.8, 2.5)), float(rng.uniform(1.4, 3.2))

    def pt(x: float, z: float) -> tuple[int, int]:
        return round(u + x * ppm), round(v - z * ppm)

    half = width / 2
    for side in (-1, 1):
        cv2.rectangle(img, pt(side * (half - 0.45), 0.0), pt(side * (half - 0.1), 0.6), (15, 15, 15), -1)
    cv2.rectangle(img, pt(-half, 0.25), pt(half, height), random_colour(rng, 20, 240), -1, cv2.LINE_AA)
    cv2.rectangle(img, pt(-half + 0.15, height * 0.6), pt(half - 0.15, height - 0.12), (50, 65, 80), -1)
    for side in (-1, 1):
        lamp = random_colour(rng, 200, 256) if rng.random() < 0.5 else (200, 20, 20)
        cv2.rectangle(img, pt(side * (half - 0.1), 0.6), pt(side * (half - 0.45), 0.8), lamp, -1)
    plate = pt(-0.26, 0.35), pt(0.26, 0.5)
    cv2.rectangle(img, *plate, (235, 235, 225), -1)
    text = "".join(rng.choice(list("ABCDEFGHKLMNPRSTUVXYZ0123456789"), 6))
    scale = 0.12 * ppm / 22
    if scale > 0.15:
        cv2.putText(img, text, pt(-0.24, 0.37), cv2.FONT_HERSHEY_SIMPLEX, scale, (20, 20, 20), 1, cv2.LINE_AA)


def draw_passers_by(
    image: np.ndarray,
    rng: np.random.Generator,
    count: int,
    focal: float,
    camera: tuple[float, float],
    pavement_m: tuple[float, float],
) -> np.ndarray:
    """A copy of `image` with `count` pedestrians and vehicles at random distances, drawn far to near.

    `camera` is its (lateral offset, height) in metres; pedestrians walk on either pavement, between
    `pavement_m` = (near, far) lateral metres from the street's axis, and vehicles drive on the road.
    """
    out = image.copy()
    h, w = out.shape[:2]
    cam_y, cam_h = camera
    items = []
    for _ in range(count):
        if rng.random() < 0.7:
            lateral = float(rng.uniform(*pavement_m)) * (1 if rng.random() < 0.5 else -1)
            items.append((float(rng.uniform(3.0, 16.0)), lateral, _person))
        else:
            items.append((float(rng.uniform(6.0, 25.0)), float(rng.uniform(-2.5, 2.5)), _vehicle))
    for depth, lateral, draw in sorted(items, key=lambda item: -item[0]):
        ppm = focal / depth
        foot = ((w - 1) / 2 - (lateral - cam_y) * ppm, (h - 1) / 2 + cam_h * ppm)
        draw(out, rng, foot, ppm)
    return out
