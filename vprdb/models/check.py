"""`vprdb models --check`: load every shipped model, run it once on an image, time it, judge the output.

A model passes when it loads from its carrier files and gives a usable result: a finite VLAD vector,
at least one keypoint, or (matchers) real inliers between the image and a known warp of it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from ..config import WORK_SIZE
from . import REGISTRY, get_encoder, get_extractor, get_matcher

# The viewpoint change between the check's image pair: rotation ~3 deg, scale ~0.92, some perspective.
CHECK_HOMOGRAPHY = np.array([[0.92, 0.05, 28.0], [-0.04, 0.95, 18.0], [1.0e-4, 5.0e-5, 1.0]])
MIN_CHECK_INLIERS = 10


def synthetic_image(size: tuple[int, int] = WORK_SIZE, seed: int = 0) -> np.ndarray:
    """A deterministic RGB image of random filled shapes: corners and blobs at many scales."""
    width, height = size
    rng = np.random.default_rng(seed)
    img = np.full((height, width, 3), 127, np.uint8)
    for _ in range(int(400 * width * height / (640 * 480)) + 20):
        color = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), int(rng.integers(3, 30)), color, -1)
        else:
            w, h = (int(v) for v in rng.integers(5, 60, 2))
            cv2.rectangle(img, (x, y), (x + w, y + h), color, -1)
    return img


def _timed(fn: Callable[[], Any], warm_up: bool = False) -> tuple[Any, float]:
    """fn's result and its milliseconds; `warm_up` runs it once untimed first (lazy init, caches)."""
    if warm_up:
        fn()
    start = time.perf_counter()
    out = fn()
    return out, (time.perf_counter() - start) * 1000.0


def _check_global(name: str, image: np.ndarray) -> tuple[float, str]:
    enc, load_ms = _timed(lambda: get_encoder(name))
    feats, ms = _timed(lambda: enc.features(image[None]), warm_up=True)
    if enc.needs_vocabulary:  # a throwaway vocabulary from this image's own cells
        enc.fit_vocabulary(feats.transpose(0, 2, 3, 1).reshape(-1, feats.shape[1]), 0)
    desc, describe_ms = _timed(lambda: enc.describe(feats)[0])
    if not np.isfinite(desc.vlad).all():
        raise ValueError("VLAD vector is not finite")
    grid = "x".join(map(str, desc.assignment.shape))
    return ms + describe_ms, f"loaded in {load_ms:.0f} ms; {desc.vlad.size}-D VLAD, {grid} cluster grid"


def check_models(image: np.ndarray | None = None) -> list[tuple[str, bool, float, str]]:
    """One (name, ok, ms, message) per shipped model, in registry order; never raises for a model.

    ms is one warm run on `image` (default: a synthetic 640x480 one), after loading and one untimed run;
    matchers are timed on the image against its warp, with features from the first extractor they
    accept (xfeat for any).
    """
    image = synthetic_image() if image is None else image
    warped = cv2.warpPerspective(image, CHECK_HOMOGRAPHY, (image.shape[1], image.shape[0]))
    size = (image.shape[1], image.shape[0])
    pairs: dict[str, tuple[Any, Any]] = {}

    def check_local(name: str) -> tuple[float, str]:
        ext, load_ms = _timed(lambda: get_extractor(name))
        feats, ms = _timed(lambda: ext.extract(image), warm_up=True)
        if len(feats) == 0:
            raise ValueError("no keypoints")
        pairs[name] = (feats, ext.extract(warped))
        return ms, f"loaded in {load_ms:.0f} ms; {len(feats)} keypoints, {feats.descriptors.shape[1]}-D"

    def check_matcher(name: str) -> tuple[float, str]:
        extractor = (REGISTRY[name].extractors or ("xfeat",))[0]
        if extractor not in pairs:
            check_local(extractor)
        q, r = pairs[extractor]
        matcher, load_ms = _timed(lambda: get_matcher(name, extractor=extractor))
        result, ms = _timed(lambda: matcher.match(q, r, image_size=size), warm_up=True)
        if result.num_inliers < MIN_CHECK_INLIERS:
            raise ValueError(f"only {result.num_inliers} inliers between the image and its warp")
        return ms, (
            f"loaded in {load_ms:.0f} ms; {result.num_inliers} inliers of {len(result.matches)} matches "
            f"({extractor}, {len(q)} x {len(r)} keypoints)"
        )

    checks = {"global": lambda n: _check_global(n, image), "local": check_local, "matcher": check_matcher}
    results = []
    for spec in REGISTRY.values():
        if not spec.shipped:
            continue
        try:
            ms, message = checks[spec.kind](spec.name)
            results.append((spec.name, True, ms, message))
        except Exception as exc:  # the check reports every failure as a line, whatever its type
            results.append((spec.name, False, 0.0, f"{type(exc).__name__}: {exc}".splitlines()[0]))
    return results
