"""The camera on the street: `Street.render` of one frame of a traverse.

A straight street runs along world x (y to the left, z up), lined on both sides by facade planes and, on
the kerb line nearer the camera, by the repeated distractors. Rendering is one `cv2.remap` per plane kind
(facades, kerb objects) into a per-pixel geometry that is computed once per lateral offset: each pixel's
ray hits a plane at a known depth, picks a rip-map level from its texture footprint (no aliasing far
away), and fades into haze with distance. Facade textures are drawn once per segment and assembled into
tiles of the route as they are needed. A second traverse sees the same world from a laterally shifted
camera under other light.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from statistics import NormalDist

import cv2
import numpy as np

from ..errors import VprdbError
from .config import REFERENCE, StreetConfig, TraverseStyle, seeded_rng
from .objects import distractors, draw_passers_by
from .planes import LEFT, RIGHT, X_LEVELS, PlaneMaps, ground_maps, plane_maps, ripmap
from .textures import facade_segment, ground_texture


@dataclass
class _Geometry:
    facades: PlaneMaps
    kerb: PlaneMaps
    ground: PlaneMaps | None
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
    ground: np.ndarray | None
    ground_offsets: tuple[np.ndarray, np.ndarray] | None


class Street:
    """One seeded street; `render(i, style)` is frame i of a traverse seen in `style`."""

    def __init__(self, config: StreetConfig = StreetConfig()):
        self.config = config
        c = config
        self.focal = c.width / 2 / math.tan(math.radians(c.hfov_deg) / 2)
        end_m = c.start_m + c.num_frames * c.step_m + c.tile_m + c.far_m + 2
        layouts = [self._layout(side, end_m) for side in (LEFT, RIGHT)]
        self._segments = [edges for edges, _ in layouts]
        self._designs = [designs for _, designs in layouts]
        ppm = c.pixels_per_metre
        self._objects = distractors(c.seed, ppm, round(c.object_height_m * ppm))
        self._paving = (
            ground_texture(c.seed, c.paving_m, c.facade_offset_m, c.kerb_offset_m, ppm)
            if c.paving_m
            else None
        )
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
        rng = seeded_rng(style.seed, 41, frame_index)
        yaw = float(rng.uniform(-1, 1)) * style.yaw_jitter_deg
        geo = self._geometry_for(cam_y, style.yaw_jitter_deg)
        tile = self._tile(int((x_m - c.start_m) // c.tile_m))
        shift = (x_m - tile.x0_m) * c.pixels_per_metre
        out = geo.background
        layers = [(tile.facades, geo.facades), (tile.kerb, geo.kerb)]
        if tile.ground is not None and geo.ground is not None:
            layers.insert(0, (tile.ground, geo.ground))
        for atlas, maps in layers:
            mx = maps.base_x + np.float32(shift) * maps.scale_x
            rgba = cv2.remap(atlas, mx, maps.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            w = rgba[..., 3] * (maps.visibility / 255)
            out = cv2.blendLinear(rgba[..., :3].astype(np.float32), out, w, 1 - w)
        image = self._view(out, geo, yaw)
        if style.passers_by:  # a busy moment or a quiet one: the count varies frame to frame
            camera = (cam_y, c.camera_height_m)
            pavement = (c.kerb_offset_m + 0.3, c.facade_offset_m - 0.3)
            count = int(rng.poisson(style.passers_by))
            image = draw_passers_by(image, rng, count, self.focal, camera, pavement)
        return _light(image, style, rng)

    # -- internals

    def _check(self, frame_index: int) -> None:
        if not 0 <= frame_index < self.config.num_frames:
            raise VprdbError(f"frame {frame_index} is outside the street (0..{self.config.num_frames - 1})")

    def _layout(self, side: int, end_m: float) -> tuple[list[tuple[int, int]], list[int | None]]:
        """Segment boundaries in level-0 pixels along one side of the street, and each one's design.

        A design fixes its fronts' width too, so look-alike buildings line up like a terrace.
        """
        c = self.config
        rng = seeded_rng(c.seed, 3, side)
        ppm, lo, hi = c.pixels_per_metre, *c.segment_width_m
        widths = seeded_rng(c.seed, 17).uniform(lo, hi, c.facade_designs) * ppm
        edges, designs, x = [], [], -int(rng.uniform(0, hi) * ppm)
        while x < end_m * ppm:
            design = int(rng.integers(c.facade_designs)) if c.facade_designs else None
            w = int(rng.uniform(lo, hi) * ppm) if design is None else int(widths[design])
            edges.append((x, x + w))
            designs.append(design)
            x += w
        return edges, designs

    def _make_segment(self, side: int, index: int) -> np.ndarray:
        a, b = self._segments[side][index]
        c = self.config
        h_max = round(c.facade_height_m * c.pixels_per_metre)
        seg = facade_segment(
            c.seed, side, index, b - a, h_max, c.pixels_per_metre, self._designs[side][index]
        )
        return np.ascontiguousarray(seg[:, ::-1]) if side == RIGHT else seg  # x runs right to left there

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
            obj = obj[:, ::-1] if side == RIGHT else obj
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
        align = 1 << (X_LEVELS - 1)
        width = -(-round((c.tile_m + c.far_m + 2) * ppm) // align) * align
        facades, foff, fyoff = ripmap([self._facade_strip(s, x0, width) for s in (LEFT, RIGHT)])
        kerb, koff, kyoff = ripmap([self._kerb_strip(s, x0, width) for s in (LEFT, RIGHT)])
        if self._paving is None:
            return _Tile(x0 / ppm, facades, (foff, fyoff), kerb, (koff, kyoff), None, None)
        period = self._paving.shape[1]
        ground, goff, gyoff = ripmap([self._paving[:, (x0 + np.arange(width)) % period]])
        return _Tile(x0 / ppm, facades, (foff, fyoff), kerb, (koff, kyoff), ground, (goff, gyoff))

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
            facades = plane_maps(
                rays,
                cam_y,
                c.camera_height_m,
                (c.facade_offset_m, c.facade_offset_m),
                c.facade_height_m,
                ppm,
                *tile0.facade_offsets,
                c.far_m,
            )
            kerb = plane_maps(
                rays,
                cam_y,
                c.camera_height_m,
                (c.kerb_offset_m, c.kerb_offset_m),
                c.object_height_m,
                ppm,
                *tile0.kerb_offsets,
                c.far_m,
            )
            ground = None
            if tile0.ground_offsets is not None:
                ground = ground_maps(
                    rays, cam_y, c.camera_height_m, c.facade_offset_m, ppm, *tile0.ground_offsets, c.far_m
                )
            self._geometry[key] = _Geometry(facades, kerb, ground, _background(h, w), (mx, my), self.focal)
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
    if style.motion_blur_px > 1:  # the camera shakes more in some frames than in others
        length = int(rng.integers(1, style.motion_blur_px + 1))
        streak = np.full((1, length), 1 / length, np.float32)
        image = cv2.filter2D(image, -1, streak, borderType=cv2.BORDER_REPLICATE)
    if style.noise > 0:  # Gaussian noise drawn as random bytes through its inverse CDF: 5x cheaper
        lut = np.array([NormalDist(0, style.noise).inv_cdf((k + 0.5) / 256) for k in range(256)])
        noise = np.round(lut).astype(np.int16)[rng.integers(0, 256, image.shape, dtype=np.uint8)]
        image = np.clip(image + noise, 0, 255).astype(np.uint8)
    return image
