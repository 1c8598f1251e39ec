"""Images that explain a map: utility masks, kept keypoints, cluster maps, match lines, the ES chart.

Pure numpy/OpenCV: RGB uint8 arrays in, a new RGB uint8 array out; inputs are never modified.
Cluster maps arrive as the encoder's (h, w) grid and are upsampled (nearest) to the image, as the
method assigns each keypoint the cluster of the cell it falls in.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from .types import upsample_assignment

RED = (220, 30, 30)  # low-ES ("dustbin") clusters; discarded keypoints; the low bin in the chart
GREEN = (40, 220, 70)  # kept keypoints; inlier match lines
BLUE = (60, 110, 200)  # the high-ES bin in the chart
INK = (40, 40, 40)

default_conf = {
    "alpha": 0.5,  # weight of an overlay's colour over the image
    "radius": 3,  # keypoint dot radius in pixels
    "gap": 8,  # pixels between the two images of a match pair
}


def _rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an RGB uint8 (H, W, 3) image, got {image.dtype} {image.shape}")
    return image


def pixel_clusters(image: np.ndarray, assignment: np.ndarray) -> np.ndarray:
    """(H, W) cluster of every pixel of `image`, from the (h, w) cell assignment."""
    h, w = _rgb(image).shape[:2]
    return upsample_assignment(assignment, (w, h))


def blend(
    image: np.ndarray, colours: np.ndarray, alpha: float, where: np.ndarray | None = None
) -> np.ndarray:
    """image * (1 - alpha) + colours * alpha, only where `where` (all pixels when None)."""
    mixed = image.astype(np.float32) * (1 - alpha) + colours.astype(np.float32) * alpha
    mixed = mixed.round().astype(np.uint8)
    if where is None:
        return mixed
    return np.where(where[..., None], mixed, image)


def grey(image: np.ndarray) -> np.ndarray:
    """The image in grey levels, still three channels (R == G == B)."""
    return np.repeat(cv2.cvtColor(_rgb(image), cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)


def colour_scale(values: np.ndarray, colormap: int = cv2.COLORMAP_JET) -> np.ndarray:
    """(N,) values in [0, 1] -> (N, 3) uint8 RGB through an OpenCV colour map (jet: 0 blue, 1 red)."""
    levels = np.clip(np.nan_to_num(np.asarray(values, np.float64), nan=0.0), 0.0, 1.0)
    bgr = cv2.applyColorMap((levels * 255).round().astype(np.uint8).reshape(-1, 1), colormap)
    return bgr.reshape(-1, 3)[:, ::-1].copy()


def cluster_palette(k: int) -> np.ndarray:
    """(k, 3) uint8 RGB, one distinct hue per cluster (fixed, so maps compare across places)."""
    hues = (np.arange(k) * 180 // k).astype(np.uint8)
    saturation = np.where(np.arange(k) % 2 == 0, 230, 150).astype(np.uint8)
    hsv = np.stack([hues, saturation, np.full(k, 230, np.uint8)], axis=1).reshape(-1, 1, 3)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB).reshape(-1, 3)


def es_mask(
    image: np.ndarray, assignment: np.ndarray, es_high: np.ndarray, alpha: float | None = None
) -> np.ndarray:
    """The ES mask: cells of low-ES clusters painted red over a grey image; kept (high-ES) cells stay grey."""
    alpha = default_conf["alpha"] if alpha is None else alpha
    cells = pixel_clusters(image, assignment)
    low = ~np.asarray(es_high, bool)[cells]
    base = grey(image)
    return blend(base, np.broadcast_to(np.array(RED, np.uint8), base.shape), alpha, low)


def cluster_ranks(ranking: np.ndarray) -> np.ndarray:
    """(K,) rank of each cluster (0 = most useful) from a ranking (cluster ids, best first)."""
    ranking = np.asarray(ranking, np.int64)
    ranks = np.empty_like(ranking)
    ranks[ranking] = np.arange(len(ranking))
    return ranks


def ps_map(
    image: np.ndarray, assignment: np.ndarray, ranking: np.ndarray, alpha: float | None = None
) -> np.ndarray:
    """The PS ranking as a colour map over the image: most useful cluster blue, least useful red (jet)."""
    alpha = default_conf["alpha"] if alpha is None else alpha
    ranks = cluster_ranks(ranking)
    k = len(ranks)
    colours = colour_scale(ranks / max(k - 1, 1))
    return blend(image, colours[pixel_clusters(image, assignment)], alpha)


def cluster_map(
    image: np.ndarray, assignment: np.ndarray, num_clusters: int, alpha: float | None = None
) -> np.ndarray:
    """The hard cluster assignment: each cluster in its own colour (`cluster_palette`) over the image."""
    alpha = default_conf["alpha"] if alpha is None else alpha
    return blend(image, cluster_palette(num_clusters)[pixel_clusters(image, assignment)], alpha)


def draw_keypoints(
    image: np.ndarray, keypoints: np.ndarray, kept: np.ndarray, radius: int | None = None
) -> np.ndarray:
    """Kept keypoints as green dots, discarded ones as red dots (kept drawn last, on top)."""
    radius = default_conf["radius"] if radius is None else radius
    out = np.ascontiguousarray(_rgb(image)).copy()
    kept = np.asarray(kept, bool)
    points = np.asarray(keypoints, np.float64).round().astype(np.int64)
    for colour, chosen in ((RED, ~kept), (GREEN, kept)):
        for x, y in points[chosen]:
            cv2.circle(out, (int(x), int(y)), radius, colour, -1, cv2.LINE_AA)
    return out


def side_by_side(left: np.ndarray, right: np.ndarray, gap: int | None = None) -> np.ndarray:
    """Two images on one white canvas, tops aligned, `gap` pixels apart."""
    gap = default_conf["gap"] if gap is None else gap
    left, right = _rgb(left), _rgb(right)
    height = max(left.shape[0], right.shape[0])
    canvas = np.full((height, left.shape[1] + gap + right.shape[1], 3), 255, np.uint8)
    canvas[: left.shape[0], : left.shape[1]] = left
    canvas[: right.shape[0], left.shape[1] + gap :] = right
    return canvas


def _draw_matches(
    canvas: np.ndarray,
    a_keypoints: np.ndarray,
    a_shift: float,
    b_keypoints: np.ndarray,
    b_shift: float,
    matches: np.ndarray,
    inliers: np.ndarray,
    colour: tuple[int, int, int] = GREEN,
    draw_outliers: bool = False,
) -> None:
    """A line per inlier match from a keypoint of image a to one of image b, each at its x offset."""
    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    inliers = np.asarray(inliers, bool)
    for (ai, bi), good in zip(matches, inliers, strict=True):
        if not (good or draw_outliers):
            continue
        a = tuple(int(v) for v in np.round(a_keypoints[ai] + (a_shift, 0.0)))
        b = tuple(int(v) for v in np.round(b_keypoints[bi] + (b_shift, 0.0)))
        cv2.line(canvas, a, b, colour if good else RED, 1, cv2.LINE_AA)
        if good:
            cv2.circle(canvas, a, 2, colour, -1, cv2.LINE_AA)
            cv2.circle(canvas, b, 2, colour, -1, cv2.LINE_AA)


def match_lines(
    query: np.ndarray,
    reference: np.ndarray,
    query_keypoints: np.ndarray,
    reference_keypoints: np.ndarray,
    matches: np.ndarray,
    inliers: np.ndarray,
    draw_outliers: bool = False,
    gap: int | None = None,
) -> np.ndarray:
    """The query (left) and the reference (right) side by side, a green line per inlier match.

    `matches` (M, 2) index the query's and the reference's keypoints; outliers are drawn thin red when asked.
    """
    gap = default_conf["gap"] if gap is None else gap
    canvas = side_by_side(query, reference, gap)
    shift = query.shape[1] + gap
    _draw_matches(
        canvas, query_keypoints, 0, reference_keypoints, shift, matches, inliers, draw_outliers=draw_outliers
    )
    return canvas


def match_panels(
    left: np.ndarray,
    query: np.ndarray,
    right: np.ndarray,
    query_keypoints: np.ndarray,
    left_matches: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    right_matches: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    colours: tuple[tuple[int, int, int], tuple[int, int, int]] = (RED, GREEN),
    gap: int | None = None,
) -> np.ndarray:
    """left | query | right on one canvas; each side's inlier matches drawn as lines to the query.

    A side's matches are (its keypoints, (M, 2) indices into the query's and its keypoints, (M,) inliers),
    or None to draw no lines to it; `colours` are the left and the right side's line colours.
    """
    gap = default_conf["gap"] if gap is None else gap
    canvas = side_by_side(side_by_side(left, query, gap), right, gap)
    query_x = left.shape[1] + gap
    sides = ((left_matches, 0, colours[0]), (right_matches, query_x + query.shape[1] + gap, colours[1]))
    for found, x, colour in sides:
        if found is not None:
            keypoints, matches, inliers = found
            _draw_matches(canvas, query_keypoints, query_x, keypoints, x, matches, inliers, colour)
    return canvas


def caption(image: np.ndarray, text: str) -> np.ndarray:
    """The image with a white strip on top holding one line of text."""
    return caption_columns(image, [(0, image.shape[1], text)])


def caption_columns(image: np.ndarray, columns: Sequence[tuple[int, int, str]]) -> np.ndarray:
    """The image with a white strip on top holding one line of text per (x, width, text) column, each
    cut to fit its width."""
    image = _rgb(image)
    strip = np.full((24, image.shape[1], 3), 255, np.uint8)
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.5
    for x, width, text in columns:
        while text and cv2.getTextSize(text, font, scale, 1)[0][0] > width - 12:
            text = text[:-1]
        cv2.putText(strip, text, (x + 6, 17), font, scale, INK, 1, cv2.LINE_AA)
    return np.concatenate([strip, image], axis=0)


def _axis_floor(values: np.ndarray) -> float:
    """Where the bars start: ES values are nearly flat, so bars from zero would all look the same."""
    lo, hi = float(values.min()), float(values.max())
    if hi <= 0 or lo <= 0 or hi - lo > 0.5 * hi:
        return min(0.0, lo)
    return max(0.0, lo - 0.5 * (hi - lo) - 1e-12)


def es_chart(es: np.ndarray, es_high: np.ndarray, size: Sequence[int] = (640, 300)) -> np.ndarray:
    """ES utility per cluster as a bar chart: high bin blue, low ("dustbin") bin red, the split dashed.

    The value axis starts below the smallest value (labelled), since ES values are nearly flat.
    """
    es = np.asarray(es, np.float64)
    es_high = np.asarray(es_high, bool)
    width, height = int(size[0]), int(size[1])
    k = len(es)
    out = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 64, 12, 30, height - 26
    floor = _axis_floor(es) if k else 0.0
    ceil = float(es.max()) if k else 1.0
    span = ceil - floor if ceil > floor else 1.0

    def y_of(value: float) -> int:
        return int(round(bottom - (value - floor) / span * (bottom - top)))

    slot = (width - left - right) / max(k, 1)
    for c in range(k):
        x0 = int(round(left + c * slot + 0.15 * slot))
        x1 = int(round(left + (c + 1) * slot - 0.15 * slot))
        cv2.rectangle(out, (x0, y_of(es[c])), (x1, bottom), BLUE if es_high[c] else RED, -1)
        cv2.putText(out, str(c), (x0, bottom + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, INK, 1, cv2.LINE_AA)
    cv2.line(out, (left, bottom), (width - right, bottom), INK, 1)
    cv2.line(out, (left, top), (left, bottom), INK, 1)
    for value in (floor, ceil):
        cv2.putText(
            out, f"{value:.3g}", (4, y_of(value) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.38, INK, 1, cv2.LINE_AA
        )
    if es_high.any() and (~es_high).any():
        split = y_of(0.5 * (es[~es_high].max() + es[es_high].min()))
        for x in range(left, width - right, 12):
            cv2.line(out, (x, split), (min(x + 6, width - right), split), INK, 1)
    legend = [(BLUE, f"high ES ({int(es_high.sum())})"), (RED, f"low ES, dustbin ({int((~es_high).sum())})")]
    x = left
    for colour, text in legend:
        cv2.rectangle(out, (x, 8), (x + 12, 20), colour, -1)
        cv2.putText(out, text, (x + 18, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.45, INK, 1, cv2.LINE_AA)
        x += 30 + 9 * len(text)
    return out
