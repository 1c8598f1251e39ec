"""The street's and the traverses' parameters, and the seeded generators that make every draw repeatable."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import VprdbError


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
    facade_designs: int = 0  # 0: every building front its own; n: fronts share n designs (look-alikes)
    paving_m: float = 0.0  # 0: a plain road; > 0: paving and road marks repeating every that many metres

    def __post_init__(self) -> None:
        if self.num_frames < 1 or self.step_m <= 0 or self.width < 16 or self.height < 16:
            raise VprdbError(f"bad StreetConfig: need frames >= 1, step > 0 and an image >= 16 px ({self})")
        if self.facade_designs < 0 or self.paving_m < 0:
            raise VprdbError(f"bad StreetConfig: facade_designs and paving_m must be >= 0 ({self})")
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
    motion_blur_px: int = 0  # longest horizontal motion-blur streak; each frame draws 1..this (0: none)
    passers_by: float = 0.0  # mean count of pedestrians and vehicles per frame, new in every frame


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
# The demo's query: dusk from the other lane, the camera shaking, passers-by in every frame.
DUSK = TraverseStyle(
    lateral_shift_m=1.0,
    brightness=0.65,
    gamma=1.5,
    colour_cast=(0.85, 0.92, 1.15),
    noise=4.0,
    yaw_jitter_deg=2.0,
    seed=1,
    motion_blur_px=6,
    passers_by=5.0,
)


def demo_street(seed: int = 0, num_frames: int = 60) -> StreetConfig:
    """The demo's street: look-alike building fronts (four designs) over paving and road marks that
    repeat every 6 m, so much of every frame is seen at many places."""
    return StreetConfig(seed=seed, num_frames=num_frames, facade_designs=4, paving_m=6.0)


def seeded_rng(*keys: int) -> np.random.Generator:
    return np.random.default_rng([int(k) & 0xFFFFFFFF for k in keys])


def random_colour(rng: np.random.Generator, lo: int = 40, hi: int = 230) -> tuple[int, int, int]:
    return tuple(int(c) for c in rng.integers(lo, hi, 3))
