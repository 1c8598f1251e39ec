"""Typed settings with their defaults in one place.

A map stores the `MapSettings` it was built with; every later command reads them back from the map
instead of guessing, so a query always uses the encoder, vocabulary size and radius the map was made with.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any, Literal

from .errors import VprdbError

PositionKind = Literal["frames", "metres"]
UtilityDistance = Literal["official", "raw"]
UtilityEstimator = Literal["exact", "sampled"]
UTILITY_ESTIMATORS: tuple[str, ...] = ("exact", "sampled")
SelectionMode = Literal["vanilla", "es", "ps", "es+ps", "clusters", "ps-soft", "es+ps-soft"]
# mnn-ransac's geometric verifier when a query names none (`vprdb.models.matchers.ESTIMATORS`).
DEFAULT_ESTIMATOR = "fundamental"
# soft mode -> the hard cut whose keypoints it reads and whose inliers it weighs by PS utility
# (utility/weighting.py)
SOFT_CUTS: dict[str, str] = {"ps-soft": "vanilla", "es+ps-soft": "es"}
SOFT_MODES: tuple[str, ...] = tuple(SOFT_CUTS)
SELECTION_MODES: tuple[str, ...] = ("vanilla", "es", "ps", "es+ps", "clusters", *SOFT_MODES)
PER_PLACE_MODES: tuple[str, ...] = ("vanilla", "es", "ps", "es+ps", *SOFT_MODES)  # each place its own
UTILITY_MODES: tuple[str, ...] = ("es", "ps", "es+ps")  # clusters dropped by ES/PS utility (compaction)
TABLE_MODES: tuple[str, ...] = ("vanilla", "clusters", "es", "ps", "es+ps")  # the paper's Table I order
SCORINGS: tuple[str, ...] = ("fused", "paper")  # how a verified shortlist is ranked

WORK_WIDTH = 640
WORK_HEIGHT = 480
WORK_SIZE = (WORK_WIDTH, WORK_HEIGHT)  # (width, height) the paper works at
# Images declaring more pixels than this are refused from their header, before any decoding: a 1 MB
# PNG can declare 20000 x 20000 (1.2 GB of pixels). 64 MP lets through the 50 MP phone sensors
# (8160 x 6144) and 61 MP full-frame cameras; the map keeps 640 x 480 anyway.
MAX_IMAGE_PIXELS = 64_000_000


@dataclass(frozen=True)
class MapSettings:
    """What a map is built with; fixed at `vprdb init` and saved in the map."""

    encoder: str = "effnet-lite0-vlad"
    encoder_weights: str | None = None  # user checkpoint (netvlad-vgg16); carriers need none
    num_clusters: int = 16
    extractor: str = "xfeat"
    extractor_weights: str | None = None  # user checkpoint (superpoint)
    max_keypoints: int = 2048
    matcher: str = "mnn-ransac"
    position_kind: PositionKind = "frames"
    positive_radius: float = 2.0  # P: frames or metres; negatives lie farther than 2P
    utility_distance: UtilityDistance = "official"
    width: int = WORK_WIDTH
    height: int = WORK_HEIGHT
    jpeg_quality: int = 90
    vocabulary_frames: int = 200  # first-traverse frames the k-means vocabulary is fitted on
    seed: int = 0
    # The exact engine (every sum exact, O(N) per new place), or the sampled estimator (O(samples) per
    # place; vprdb/utility/estimator.py). A map starts exact and moves to the estimator when it reaches
    # `utility_switch_at` places (None or 0: never; or on `vprdb utility --estimator sampled`). At 10k
    # places the kept cluster sets its readers estimate agree with the exact engine's for 0.984 of a
    # synthetic map's places, while an exact insert there costs ~100 ms and grows with N (README "How
    # big can a map get").
    utility_estimator: UtilityEstimator = "exact"
    utility_switch_at: int | None = 10_000
    utility_samples: int = 1024  # reservoir of the sampled estimator
    utility_refresh: int = 2  # stalest places the estimator re-estimates after each new place

    def __post_init__(self) -> None:
        if self.num_clusters not in (8, 16, 32, 64, 128):
            raise VprdbError(f"num_clusters must be one of 8, 16, 32, 64, 128 (got {self.num_clusters})")
        # nan compares false with everything: `radius <= 0` let it through, and every ES came out 0
        if not _is_number(self.positive_radius) or not (0 < self.positive_radius < math.inf):
            raise VprdbError(f"positive_radius must be a finite number > 0 (got {self.positive_radius!r})")
        for name, low, high in (
            ("max_keypoints", 1, 1_000_000),
            ("width", 16, 8192),
            ("height", 16, 8192),
            ("jpeg_quality", 1, 100),
            ("vocabulary_frames", 1, 1_000_000),
            ("utility_samples", 1, 1_000_000),
            ("utility_refresh", 0, 64),
        ):
            _check_int(name, getattr(self, name), low, high)
        for name in ("encoder", "extractor", "matcher"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise VprdbError(f"{name} must be a model name (got {getattr(self, name)!r})")
        if self.position_kind not in ("frames", "metres"):
            raise VprdbError(f"position_kind must be 'frames' or 'metres' (got {self.position_kind!r})")
        if self.utility_distance not in ("official", "raw"):
            raise VprdbError(f"utility_distance must be 'official' or 'raw' (got {self.utility_distance!r})")
        if self.utility_estimator not in UTILITY_ESTIMATORS:
            raise VprdbError(
                f"utility_estimator must be one of {', '.join(UTILITY_ESTIMATORS)} "
                f"(got {self.utility_estimator!r})"
            )
        if self.utility_switch_at is not None:
            _check_int("utility_switch_at", self.utility_switch_at, 0, 10**12)
            if self.utility_switch_at == 0:  # never, stored as None as in maps from before the estimator
                object.__setattr__(self, "utility_switch_at", None)

    @property
    def aligned_traverses(self) -> bool:
        """Frame positions put frame i of every traverse at position i: the map's traverses are aligned
        (its utility already counts them as one place), so the sequence filter runs one chain of spots."""
        return self.position_kind == "frames"

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> MapSettings:
        return from_dict(cls, json.loads(text))


@dataclass(frozen=True)
class QuerySettings:
    """How a query is answered; defaults follow the paper (C=20, X=10, ES+PS)."""

    mode: SelectionMode = "es+ps"
    matcher: str | None = None  # None: the map's matcher
    estimator: str | None = None  # mnn-ransac's geometric verifier; None: the default (fundamental)
    top_c: int = 20  # for each traverse that sees the shortlist's places (copies of a route: T x C)
    top_x: int | None = None  # None: 10 for ps, X'-1 for es+ps
    clusters: tuple[int, ...] = ()  # for mode "clusters" (the Cluster Consistency baseline)
    threads: int = 2  # candidates verified in parallel (OpenCV releases the GIL)
    cache_places: int = 256  # kept keypoints of recent candidates held in memory (a stream revisits them)
    scoring: str = "fused"  # "fused": global and local evidence (vprdb/scoring.py); "paper": inliers only
    soft_power: float = 4.0  # a soft mode's inlier weight: PS utility ^ soft_power (docs/soft-weighting.md)
    # Single frames under the fused ranking: verify the first min_verified candidates by retrieval, then
    # `threads` at a time, and stop once one stands decisive_z wrong-pair spreads above chance (None:
    # verify all C). Picked on GardensPoint day_right -> night_right: 13 of 20 verified, at the same
    # Recall@1 in every selection mode on the replayed matches (docs/scoring.md).
    decisive_z: float | None = 8.0
    min_verified: int = 10

    def __post_init__(self) -> None:
        if self.mode not in SELECTION_MODES:
            raise VprdbError(f"mode must be one of {', '.join(SELECTION_MODES)} (got {self.mode!r})")
        _check_int("top_c", self.top_c, 1, 10_000)
        if self.top_x is not None:
            _check_int("top_x", self.top_x, 1, 128)  # 0 would keep no keypoint: every answer a guess
        _check_int("threads", self.threads, 1, 256)
        _check_int("cache_places", self.cache_places, 0, 1_000_000)
        if self.scoring not in SCORINGS:
            raise VprdbError(f"scoring must be one of {', '.join(SCORINGS)} (got {self.scoring!r})")
        if not _is_number(self.soft_power) or not 0 <= self.soft_power <= 64:
            raise VprdbError(f"soft_power must be a number in 0..64 (got {self.soft_power!r})")
        if self.decisive_z is not None and (not _is_number(self.decisive_z) or not self.decisive_z > 0):
            raise VprdbError(f"decisive_z must be a positive number or None (got {self.decisive_z!r})")
        _check_int("min_verified", self.min_verified, 1, 10_000)
        if self.mode == "clusters" and not self.clusters:
            raise VprdbError("mode 'clusters' needs a cluster list (--clusters 0,3,5)")


@dataclass(frozen=True, kw_only=True)  # by name only: the fields have grown and will again
class SequenceSettings:
    """The causal place filter (`--sequence`); why these values: vprdb/sequence.py's docstring."""

    # the fastest the stream may move along the map, in places per frame, either way; a track that
    # keeps running at it doubles it once (`vprdb.sequence.PlaceFilter`)
    max_speed: int = 3
    speed_change: float = 0.1  # per frame, the chance the speed steps to a neighbouring one
    slip: float = 0.2  # per frame, the chance the stream lands one place short of or past its speed
    jump_probability: float = 0.05  # mass spread uniformly over all places each frame
    score_power: float = 1.0  # evidence exponent on a candidate's score over the shortlist's median
    unlisted_likelihood: float = 1.0  # a place outside the shortlist, against a below-median candidate
    trust_mass: float = 0.3  # belief mass above which the sequence answer is trusted
    # Once the track is trusted, verify only the candidates within verify_reach places of it (None:
    # verify all) and the first verify_first by retrieval, the way out of a wrong track. On GardensPoint,
    # Nordland and the synthetic street about 12 of the 20 candidates were verified, at a sequence
    # Recall@1 within 0.7 of verifying all (docs/sequence-tuning.md).
    verify_reach: int | None = 12
    verify_first: int = 5


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _check_int(name: str, value: Any, low: int, high: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise VprdbError(f"{name} must be an integer in {low}..{high} (got {value!r})")


PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "fast": {"encoder": "effnet-lite0-vlad", "extractor": "xfeat", "max_keypoints": 1024},
    "accurate": {"encoder": "effnet-lite2-vlad", "extractor": "aliked-n16", "matcher": "lightglue"},
    "paper": {"encoder": "netvlad-vgg16", "extractor": "superpoint", "matcher": "mnn-ransac"},
}

# How the embedded demo verifies its candidates (vprdb/demo.py says why).
DEMO_QUERY = QuerySettings(top_c=10, estimator="usac_accurate")


def from_dict(cls: type, values: dict[str, Any]) -> Any:
    """Build a settings dataclass, refusing unknown keys with a clear message."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise VprdbError(f"unknown {cls.__name__} keys: {', '.join(unknown)}")
    clean = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    return cls(**clean)


def map_settings(preset: str = "default", **overrides: Any) -> MapSettings:
    """Settings of a named preset, with explicit overrides merged on top (None means 'not given')."""
    if preset not in PRESETS:
        raise VprdbError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    values = dict(PRESETS[preset])
    values.update({k: v for k, v in overrides.items() if v is not None})
    return from_dict(MapSettings, values)


def parse_clusters(text: str) -> tuple[int, ...]:
    """A cluster list as typed on the command line, '0,3,5'."""
    try:
        return tuple(int(c) for c in text.split(",") if c.strip())
    except ValueError:
        raise VprdbError(f"--clusters must be integers separated by commas (got {text!r})") from None


def parse_top_x_values(text: str, num_clusters: int, default_all: bool) -> tuple[int, ...]:
    """Top-X values of a sweep, '5,6,7' or '4-8'; empty means 1..K when `default_all`, else none."""
    if not text.strip():
        return tuple(range(1, num_clusters + 1)) if default_all else ()
    values: list[int] = []
    try:
        for part in (p.strip() for p in text.split(",") if p.strip()):
            lo, _, hi = part.partition("-")
            values += range(int(lo), int(hi or lo) + 1)
    except ValueError:
        raise VprdbError(
            f"--sweep-x must be integers or ranges like 4-8, separated by commas (got {text!r})"
        ) from None
    return tuple(dict.fromkeys(values))
