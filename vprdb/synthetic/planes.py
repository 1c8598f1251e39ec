"""Rip-map atlases of the street's textures and the per-pixel lookups of a camera into them."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

LEFT, RIGHT = 0, 1
X_LEVELS = 7  # rip-map levels along the street (grazing views minify x far more than z)
_Z_LEVELS = 4
_PAD = 4  # transparent pixels between rip-map blocks, so bilinear lookups never bleed


def ripmap(strips: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (x level, z level) reductions of each side's strip in one atlas.

    Returns the atlas, the x offset of each x level (columns) and the y offset of each (side, z level).
    """
    h0, w0 = strips[0].shape[:2]
    widths = [w0 >> lx for lx in range(X_LEVELS)]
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
class PlaneMaps:
    """Per-pixel lookups into one atlas, for a camera at x = 0; a frame only adds its x shift."""

    base_x: np.ndarray  # (H, W) float32 atlas column at x shift 0 (-1e4 where no plane is hit)
    scale_x: np.ndarray  # (H, W) float32 2**-lx: atlas columns per level-0 pixel of shift
    map_y: np.ndarray  # (H, W) float32 atlas row
    visibility: np.ndarray  # (H, W) float32 1 - haze, 0 where no plane is hit


def plane_maps(
    rays: np.ndarray,
    cam_y: float,
    cam_h: float,
    offsets: tuple[float, float],
    height_m: float,
    ppm: int,
    xoff: np.ndarray,
    yoff: np.ndarray,
    far_m: float,
) -> PlaneMaps:
    """Intersect every pixel's ray with the left (y = +offset) and right (y = -offset) vertical planes."""
    dx, dy, dz = rays
    left = dy > 0
    lateral = np.where(left, offsets[0] - cam_y, -offsets[1] - cam_y)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(np.abs(dy) > 1e-9, lateral / dy, np.inf)
    x = t * dx
    z = cam_h + t * dz
    valid = np.isfinite(t) & (t > 0) & (x < far_m) & (z >= 0) & (z <= height_m)
    side = np.where(left, LEFT, RIGHT)
    return _lookups(x * ppm, (height_m - z) * ppm, valid, side, xoff, yoff, np.hypot(x, lateral) / far_m)


def ground_maps(
    rays: np.ndarray,
    cam_y: float,
    cam_h: float,
    half_width_m: float,
    ppm: int,
    xoff: np.ndarray,
    yoff: np.ndarray,
    far_m: float,
) -> PlaneMaps:
    """Intersect every pixel's ray with the ground (z = 0) between the facades (|y| <= half_width_m).

    The ground's atlas row 0 is its left edge (y = +half_width_m).
    """
    dx, dy, dz = rays
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dz < -1e-9, cam_h / -dz, np.inf)
    x = t * dx
    y = cam_y + t * dy
    valid = np.isfinite(t) & (x < far_m) & (np.abs(y) <= half_width_m)
    side = np.zeros(x.shape, np.int64)
    return _lookups(
        x * ppm, (half_width_m - y) * ppm, valid, side, xoff, yoff, np.hypot(x, y - cam_y) / far_m
    )


def _lookups(
    tx: np.ndarray,
    tz: np.ndarray,
    valid: np.ndarray,
    side: np.ndarray,
    xoff: np.ndarray,
    yoff: np.ndarray,
    distance: np.ndarray,
) -> PlaneMaps:
    """Atlas lookups of the hit texels (tx along the street, tz down the strip, in level-0 pixels), each
    from the rip-map level of its footprint; `distance` is in units of the haze's far distance."""
    tx = np.where(valid, tx, 0).astype(np.float32)
    tz = np.where(valid, tz, 0).astype(np.float32)

    def footprint(a: np.ndarray) -> np.ndarray:
        gu = np.abs(np.diff(a, axis=1, append=a[:, -1:]))
        gv = np.abs(np.diff(a, axis=0, append=a[-1:, :]))
        return np.maximum(gu, gv)

    fx, fz = footprint(tx), footprint(tz)
    lx = np.clip(np.round(np.log2(np.maximum(fx, 1e-6))), 0, X_LEVELS - 1).astype(np.int64)
    lz = np.clip(np.round(np.log2(np.maximum(fz, 1e-6))), 0, _Z_LEVELS - 1).astype(np.int64)
    sx, sz = (0.5**lx).astype(np.float32), (0.5**lz).astype(np.float32)
    base_x = np.where(valid, xoff[lx] + tx * sx - 0.5, -1e4).astype(np.float32)
    map_y = np.where(valid, yoff[side, lz] + tz * sz - 0.5, -1e4).astype(np.float32)
    haze = np.clip(distance, 0, 1) ** 1.5
    vis = np.where(valid, 1 - haze, 0).astype(np.float32)
    return PlaneMaps(base_x, sx, map_y, vis)
