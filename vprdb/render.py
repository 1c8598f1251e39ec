"""A map's places drawn as images: one overlay on a stored image, PNG files, the trajectory's scene points.

What `vprdb render` writes and what the web view shows are the same pictures, drawn here from one
snapshot of the map's utility. Needs neither torch nor viser: rendering a report touches no model.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from . import overlays, utility
from .errors import VprdbError
from .images import decode_jpeg
from .store import MapStore
from .types import LocalFeatures
from .utility import UtilityView

OVERLAYS = ("image", "es", "ps", "keypoints", "clusters")
OVERLAY_HELP = {
    "image": "the stored image",
    "es": "low-ES (dustbin) clusters red, kept clusters grey",
    "ps": "PS ranking: blue most useful cluster, red least",
    "keypoints": "green kept keypoints, red discarded",
    "clusters": "one colour per cluster of the assignment map",
}
SCENE_EXTENT = 10.0  # the trajectories are scaled to fit this many scene units


class PlaceRenderer:
    """The overlays of a map's places, from one snapshot of its utility (`UtilityView`)."""

    def __init__(self, store: MapStore, view: UtilityView | None = None) -> None:
        self.store = store
        self.view = store.utility_view() if view is None else view

    def image(self, place_id: int) -> np.ndarray:
        return decode_jpeg(self.store.place_image(place_id))

    def _row(self, place_id: int) -> int:
        if place_id not in self.view.row:
            raise VprdbError(f"{self.store.target}: no place with id {place_id}")
        return self.view.row[place_id]

    def kept_clusters(
        self, place_id: int, mode: str = "es+ps", top_x: int | None = None, clusters: tuple[int, ...] = ()
    ) -> np.ndarray:
        """(K,) bool: the clusters whose keypoints the place keeps under a selection mode."""
        i = self._row(place_id)
        return utility.select_clusters(
            mode,
            self.view.ranking(i),
            self.view.presence[i],
            self.view.es_high,
            top_x=top_x,
            clusters=clusters,
        )

    def keypoints(self, place_id: int) -> tuple[LocalFeatures, np.ndarray]:
        """All the place's keypoints and their clusters."""
        return self.store.keypoints([place_id])[place_id]

    def render(
        self,
        place_id: int,
        overlay: str,
        mode: str = "es+ps",
        top_x: int | None = None,
        kept: np.ndarray | None = None,
    ) -> np.ndarray:
        """The place's image with one overlay; `kept` (K,) overrides the clusters `mode` keeps."""
        if overlay not in OVERLAYS:
            raise VprdbError(f"unknown overlay {overlay!r}; choose one of {', '.join(OVERLAYS)}")
        image = self.image(place_id)
        i = self._row(place_id)
        if overlay == "image":
            return image
        if overlay == "keypoints":
            kept = self.kept_clusters(place_id, mode, top_x) if kept is None else np.asarray(kept, bool)
            features, clusters = self.keypoints(place_id)
            return overlays.draw_keypoints(image, features.keypoints, utility.keypoint_mask(kept, clusters))
        assignment = self.store.place_assignment(place_id)
        if overlay == "es":
            return overlays.es_mask(image, assignment, self.view.es_high)
        if overlay == "ps":
            return overlays.ps_map(image, assignment, self.view.ranking(i))
        return overlays.cluster_map(image, assignment, self.store.settings.num_clusters)


def render_place(
    store: MapStore, place_id: int, overlay: str, mode: str = "es+ps", top_x: int | None = None
) -> np.ndarray:
    """One place's image with an overlay (es, ps, keypoints, clusters, image), RGB uint8: `vprdb render`."""
    return PlaceRenderer(store).render(place_id, overlay, mode, top_x)


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an RGB image as PNG (whatever the file's suffix says)."""
    path = Path(path)
    ok, buffer = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR))
    if not ok:
        raise VprdbError(f"{path}: cannot encode a {image.shape} image as PNG")
    try:
        path.write_bytes(buffer.tobytes())
    except OSError as e:
        raise VprdbError(f"{path}: cannot write the PNG ({e.strerror})") from None
    return path


def kept_fractions(counts: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """(N,) fraction of each place's keypoints that lie in its kept clusters (1 for a place without any)."""
    total = counts.sum(1)
    return np.where(total > 0, (counts * kept).sum(1) / np.maximum(total, 1), 1.0)


def trajectory_points(view: UtilityView, position_kind: str) -> np.ndarray:
    """(N, 3) scene points of every place, scaled to fit `SCENE_EXTENT` and centred on the origin.

    Metric maps use the positions; frame maps (and places without a position) put the frame index on x
    and give each traverse its own lane on y, so traverses of one route do not hide each other.
    """
    n = len(view.place_ids)
    if n == 0:
        return np.zeros((0, 3), np.float32)
    lanes = np.unique(view.traverse_ids, return_inverse=True)[1].astype(np.float64)
    xy = np.asarray(view.positions, np.float64).copy()
    fallback = np.stack([view.seq_index.astype(np.float64), np.zeros(n)], 1)
    missing = ~np.isfinite(xy).all(1)
    xy[missing] = fallback[missing]
    if position_kind == "frames" or missing.all():
        lane_width = max(1.0, 0.08 * float(np.ptp(xy[:, 0])))
        xy[:, 1] = lanes * lane_width
    lo, hi = xy.min(0), xy.max(0)
    scale = SCENE_EXTENT / max(float((hi - lo).max()), 1e-9)
    return np.concatenate([(xy - (lo + hi) / 2) * scale, np.zeros((n, 1))], 1).astype(np.float32)
