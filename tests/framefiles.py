"""Small image files the source tests write: seeded JPEGs at given paths."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def image(seed: int = 0, h: int = 48, w: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST)


def jpeg(seed: int = 0) -> bytes:
    return cv2.imencode(".jpg", image(seed))[1].tobytes()


def write(path: Path, data: bytes | None = None, seed: int = 0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(jpeg(seed) if data is None else data)
    return path


def names(frames) -> list[str]:
    return [f.name for f in frames]
