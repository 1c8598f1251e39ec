"""The web view (viser): why a place matched and what the map keeps, in the browser.

- Place browser: a traverse and a place, the stored image with one overlay (ES mask, PS ranking,
  kept/discarded keypoints, cluster map) under a selection mode.
- Map: ES utility per cluster as a bar chart (two bins), every traverse's trajectory in the 3D scene,
  coloured by the fraction of keypoints kept, the selected place marked.
- Query: the latest query (pushed by `show_query`, or uploaded in the page and answered here), its top-C
  candidates, the best match with its inlier lines, and the candidate's kept keypoints.

The server binds 127.0.0.1 unless told otherwise and only ever sends images decoded from the map or
uploaded by the page; it never reads a file named by a client. It reads one snapshot of the map's
utility when it starts: places ingested later appear after a restart. The pictures are drawn by
`vprdb.render`, as `vprdb render` draws them.
"""

from __future__ import annotations

import atexit
import dataclasses
import errno
import socket
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, redirect_stdout
from pathlib import Path

import cv2
import numpy as np
import viser

from . import overlays
from .config import QuerySettings
from .errors import BadFrameError, VprdbError
from .images import decode_image, to_working
from .pipeline import Localizer, QueryResult, prepare_frame
from .render import OVERLAY_HELP, OVERLAYS, SCENE_EXTENT, PlaceRenderer, kept_fractions, trajectory_points
from .sources import Frame
from .store import MapStore

VIEW_MODES = ("vanilla", "es", "ps", "es+ps")
SELECTED_COLOUR = (255, 40, 40)
QUERY_COLOUR = (255, 150, 0)


def _md(text: str) -> str:
    """Text shown verbatim in viser's markdown (file names may hold markdown or HTML characters)."""
    return "".join("\\" + c if c in "\\`*_{}[]()<>#+-.!|~" else c for c in str(text))


def _ascii(text: str) -> str:
    """OpenCV draws ASCII only."""
    return str(text).encode("ascii", "replace").decode("ascii")


class MapViewer:
    """A viser server showing one map opened read-only; `show_query` pushes a query result to every page."""

    def __init__(
        self,
        store: MapStore,
        host: str = "127.0.0.1",
        port: int = 8080,
        query: QuerySettings = QuerySettings(),
        owns_store: bool = False,
    ) -> None:
        self.store = store
        self.query = query
        self._owns_store = owns_store
        self._lock = threading.RLock()  # rendering and GUI updates
        self._upload_lock = threading.Lock()  # one uploaded query at a time
        self._quiet = False
        self._localizer: Localizer | None = None
        with store.snapshot():  # the view and the counts of one map, whoever commits meanwhile
            self.renderer = PlaceRenderer(store)
            counts_ids, self.counts = store.keypoint_counts()
        self.view = self.renderer.view
        if not np.array_equal(counts_ids, self.view.place_ids):
            raise VprdbError(f"{store.target}: keypoint counts and utility rows disagree on the places")
        self.traverse_names = {t.id: t.name for t in store.traverses()}
        self.places: dict[str, list[int]] = {}
        for tid, name in self.traverse_names.items():
            rows = np.flatnonzero(self.view.traverse_ids == tid)
            if rows.size:
                rows = rows[np.argsort(self.view.seq_index[rows], kind="stable")]
                self.places[name] = [int(p) for p in self.view.place_ids[rows]]
        self.current: int | None = None
        self.last_query: QueryResult | None = None

        self.asked_port = port
        self.server = _start_server(host, listen_port(host, port))
        self._stopped = False
        atexit.unregister(self.server.stop)  # our stop keeps viser's farewell off stdout
        atexit.register(self.stop)
        self.server.gui.configure_theme(control_width="large", show_share_button=False)
        self.server.gui.set_panel_label(f"vprdb · {Path(store.target).name}")
        self.server.gui.main_panel.dock_right()
        self.server.gui.main_panel.set_width(440)
        self._build_place_gui()
        self._build_map_gui()
        self._build_query_gui()
        self._build_scene()
        first = next(iter(self.places.values()), None)
        if first:
            self.select_place(first[0])

    # -- lifecycle ----------------------------------------------------------------------------------

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def wait_for_ctrl_c(self) -> None:
        """Serve until Ctrl-C, then stop: the end of a `vprdb serve` run, not an error."""
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            self.stop()

    def stop(self) -> None:
        """Stop the server (idempotent; also run at exit). viser prints "Server stopped" from its event
        loop thread as it ends, so the thread is awaited while stdout points at stderr."""
        if self._stopped:
            return
        self._stopped = True
        atexit.unregister(self.stop)
        with redirect_stdout(sys.stderr):
            self.server.stop()
            loop_thread = getattr(getattr(self.server, "_websock_server", None), "_server_thread", None)
            if loop_thread is not None:
                loop_thread.join(timeout=10.0)
        if self._localizer is not None:
            self._localizer.close()
        if self._owns_store:
            self.store.close()

    # -- GUI ----------------------------------------------------------------------------------------

    def _build_place_gui(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Place browser"):
            if not self.places:
                self.place_info = gui.add_markdown("The map has no places yet: ingest a traverse first.")
                return
            names = list(self.places)
            self.traverse = gui.add_dropdown("Traverse", names, initial_value=names[0])
            self.place = gui.add_slider(
                "Place", min=0, max=len(self.places[names[0]]) - 1, step=1, initial_value=0
            )
            self.overlay = gui.add_dropdown("Overlay", OVERLAYS, initial_value="es")
            self.mode = gui.add_dropdown("Selection mode", VIEW_MODES, initial_value="es+ps")
            self.place_info = gui.add_markdown("")
            self.place_image = gui.add_image(
                np.zeros((48, 64, 3), np.uint8), label="Place image", format="jpeg", jpeg_quality=85
            )
        self.traverse.on_update(lambda _: self._on_traverse())
        self.place.on_update(lambda _: self._on_place())
        self.overlay.on_update(lambda _: self._refresh_place())
        self.mode.on_update(lambda _: self._on_mode())

    def _build_map_gui(self) -> None:
        gui = self.server.gui
        es, high = self.view.es, self.view.es_high
        with gui.add_folder("Map"):
            self.es_chart = gui.add_image(
                overlays.es_chart(es, high), label="ES utility per cluster", format="png"
            )
            low = ", ".join(str(k) for k in np.flatnonzero(~high)) or "none"
            ratio = f"{es.max() / es.min():.3f}" if es.size and es.min() > 0 else "n/a"
            traverses = ", ".join(f"{_md(n)} ({len(p)})" for n, p in self.places.items()) or "none"
            gui.add_markdown(
                f"**{len(self.view.place_ids)} places** · traverses: {traverses}  \n"
                f"low-ES (dustbin) clusters: {low} · ES max/min {ratio}"
            )
            self.trajectory_info = gui.add_markdown("")

    def _build_query_gui(self) -> None:
        gui = self.server.gui
        panel = gui.add_panel()
        with panel.add_tab("Query"):
            self.upload = gui.add_upload_button("Upload a query image", mime_type="image/*")
            self.query_status = gui.add_markdown(
                "No query yet: run `vprdb query MAP FRAMES --view`, or upload an image."
            )
            self.query_image = gui.add_image(
                np.zeros((48, 64, 3), np.uint8), label="Query image", format="jpeg", visible=False
            )
            self.candidates = gui.add_markdown("")
            self.match_image = gui.add_image(
                np.zeros((48, 64, 3), np.uint8), label="Best match (inliers)", format="jpeg", visible=False
            )
            self.kept_image = gui.add_image(
                np.zeros((48, 64, 3), np.uint8),
                label="Candidate kept keypoints",
                format="jpeg",
                visible=False,
            )
        panel.dock_left()
        panel.set_width(460)
        self.upload.on_upload(
            lambda event: self.query_upload(event.target.value.name, event.target.value.content)
        )

    def _build_scene(self) -> None:
        scene = self.server.scene
        self.points = trajectory_points(self.view, self.store.settings.position_kind)
        longest = max((len(p) for p in self.places.values()), default=1)
        self.point_size = float(np.clip(0.6 * SCENE_EXTENT / longest, 0.03, 0.3))
        scene.set_up_direction("+z")
        scene.add_grid("/grid", SCENE_EXTENT * 1.2, SCENE_EXTENT * 1.2, cell_size=SCENE_EXTENT / 10)
        self.clouds: dict[str, viser.PointCloudHandle] = {}
        for name, ids in self.places.items():
            rows = [self.view.row[p] for p in ids]
            node = name.replace("/", "_")  # a slash would nest scene nodes
            self.clouds[name] = scene.add_point_cloud(
                f"/traverses/{node}",
                self.points[rows],
                np.zeros((len(rows), 3), np.uint8),
                point_size=self.point_size,
                point_shape="circle",
                point_shading="flat",
            )
            start = self.points[rows[0]] + np.array([0.0, -3 * self.point_size, 0.0], np.float32)
            scene.add_label(f"/labels/{node}", name, position=tuple(float(v) for v in start))
        self.selected = scene.add_icosphere(
            "/selected", radius=self.point_size, color=SELECTED_COLOUR, visible=False
        )
        self.query_marker = scene.add_icosphere(
            "/query_best", radius=self.point_size, color=QUERY_COLOUR, visible=False
        )
        self.server.initial_camera.position = (0.0, -0.8 * SCENE_EXTENT, 0.8 * SCENE_EXTENT)
        self.server.initial_camera.look_at = (0.0, 0.0, 0.0)
        self._colour_trajectories()

    # -- place browser ------------------------------------------------------------------------------

    def _on_traverse(self) -> None:
        if self._quiet:
            return
        ids = self.places[self.traverse.value]
        with self._silenced():
            self.place.max = len(ids) - 1
            self.place.value = min(int(self.place.value), len(ids) - 1)
        self.current = ids[int(self.place.value)]
        self._refresh_place()

    def _on_place(self) -> None:
        if self._quiet:
            return
        self.current = self.places[self.traverse.value][int(self.place.value)]
        self._refresh_place()

    def _on_mode(self) -> None:
        self._colour_trajectories()
        self._refresh_place()

    @contextmanager
    def _silenced(self) -> Iterator[None]:
        """Set widgets from code without their callbacks redrawing the place once per widget."""
        self._quiet = True
        try:
            yield
        finally:
            self._quiet = False

    def select_place(self, place_id: int) -> None:
        """Show a place in the browser (as choosing its traverse and index in the page does)."""
        info = self.store.place(place_id)
        ids = self.places[info.traverse]
        with self._silenced():
            self.traverse.value = info.traverse
            self.place.max = len(ids) - 1
            self.place.value = ids.index(place_id)
        self.current = place_id
        self._refresh_place()

    def _refresh_place(self) -> None:
        if self.current is None:
            return
        with self._lock:
            pid, mode, overlay = self.current, self.mode.value, self.overlay.value
            i = self.view.row[pid]
            info = self.store.place(pid)
            kept = self.renderer.kept_clusters(pid, mode)
            total = int(self.counts[i].sum())
            kept_n = int((self.counts[i] * kept).sum())
            self.place_image.image = self.renderer.render(pid, overlay, mode)
            where = "" if info.x is None else f" · x {info.x:.1f}, y {info.y:.1f}"
            share = f" ({100 * kept_n / total:.0f}%)" if total else ""
            self.place_info.content = (
                f"**Place {pid}** · traverse {_md(info.traverse)} · frame {info.seq_index}{where}  \n"
                f"{kept_n} of {total} keypoints kept under {_md(mode)}{share} · "
                f"clusters kept: {' '.join(str(k) for k in np.flatnonzero(kept)) or 'none'}  \n"
                f"overlay: {_md(overlay)} · {_md(OVERLAY_HELP[overlay])}"
            )
            self.selected.position = tuple(float(v) for v in self.points[i])
            self.selected.visible = True

    def _colour_trajectories(self) -> None:
        mode = self.mode.value if self.places else "es+ps"
        fractions = kept_fractions(self.counts, self.view.kept_masks(mode))
        for name, ids in self.places.items():
            rows = [self.view.row[p] for p in ids]
            self.clouds[name].colors = overlays.colour_scale(fractions[rows], cv2.COLORMAP_VIRIDIS)
        span = f"{100 * fractions.min():.0f}-{100 * fractions.max():.0f}%" if fractions.size else "n/a"
        self.trajectory_info.content = (
            f"3D scene: each traverse's places, coloured by the fraction of keypoints kept under "
            f"{_md(mode)} (purple 0%, yellow 100%; this map {span}); red marks the selected place, "
            "orange the last query's best match."
        )

    # -- query --------------------------------------------------------------------------------------

    def show_query(
        self, frame_name: str, image: np.ndarray, result: QueryResult, localizer: Localizer | None = None
    ) -> None:
        """Show a query result: the image, the top-C candidates, the best match and its kept keypoints.

        localizer: the one that answered the query, whose kept clusters the candidates were matched with;
        None means this viewer's query settings. The match lines need `result.features` and
        `result.matches` (`localize(..., keep_matches=True)`).
        """
        with self._lock:
            self.last_query = result
            self.query_image.image = image
            self.query_image.visible = True
            total = result.timings_ms.get("total", 0.0)
            if not result.candidates:
                self.query_status.content = f"**Query** {_md(frame_name)}: no candidates ({total:.0f} ms)"
                return
            best = result.best
            kept_row = self._kept_row(best.place_id, localizer)
            traverse, seq = self._where(best.place_id)
            self.query_status.content = (
                f"**Query** {_md(frame_name)} → **place {best.place_id}** ({_md(traverse)} "
                f"frame {seq}) · score {best.score:.4f} · {best.inliers} inliers · "
                f"{result.query_keypoints} query keypoints · {total:.0f} ms"
            )
            self.candidates.content = self._candidate_table(result)
            self.match_image.image = self._match_image(frame_name, image, result, kept_row)
            self.match_image.visible = True
            self.kept_image.image = self.renderer.render(best.place_id, "keypoints", kept=kept_row)
            self.kept_image.visible = True
            row = self.view.row.get(best.place_id)
            if row is not None:  # a place ingested after the viewer started has no point in the scene
                self.query_marker.position = tuple(float(v) for v in self.points[row])
            self.query_marker.visible = row is not None

    def _kept_row(self, place_id: int, localizer: Localizer | None) -> np.ndarray:
        if localizer is not None:
            return localizer.kept_clusters(place_id)
        q = self.query
        return self.renderer.kept_clusters(place_id, q.mode, q.top_x, q.clusters)

    def _where(self, place_id: int) -> tuple[str, int]:
        """(traverse name, frame index) of a place, from the snapshot when it holds the place."""
        i = self.view.row.get(place_id)
        if i is None:
            info = self.store.place(place_id)
            return info.traverse, info.seq_index
        return self.traverse_names.get(int(self.view.traverse_ids[i]), "?"), int(self.view.seq_index[i])

    def _candidate_table(self, result: QueryResult) -> str:
        lines = [
            "| rank | place | traverse | frame | score | inliers | kept kpts | global dist |",
            "|---:|---:|---|---:|---:|---:|---:|---:|",
        ]
        for rank, c in enumerate(result.candidates, 1):
            traverse, seq = self._where(c.place_id)
            lines.append(
                f"| {rank} | {c.place_id} | {_md(traverse)} | {seq} | {c.score:.4f} | {c.inliers} | "
                f"{c.kept_keypoints} | {c.global_distance:.3f} |"
            )
        return f"**Top {len(result.candidates)} candidates** (best first)\n\n" + "\n".join(lines)

    def _match_image(
        self, frame_name: str, image: np.ndarray, result: QueryResult, kept_row: np.ndarray
    ) -> np.ndarray:
        best = result.best
        reference = self.renderer.image(best.place_id)
        match = (result.matches or {}).get(best.place_id)
        ref = self.store.keypoints([best.place_id], {best.place_id: kept_row})[best.place_id][0]
        if match is None or result.features is None:
            pair, note = overlays.side_by_side(image, reference), "matches not kept"
        elif len(ref) != best.kept_keypoints:  # matched under other kept clusters: indices would lie
            pair, note = overlays.side_by_side(image, reference), "kept keypoints differ from the query's"
        else:
            pair = overlays.match_lines(
                image, reference, result.features.keypoints, ref.keypoints, match.matches, match.inliers
            )
            note = f"{match.num_inliers} inliers"
        return overlays.caption(pair, _ascii(f"query {frame_name}  |  place {best.place_id}: {note}"))

    def query_upload(self, name: str, data: bytes) -> QueryResult | None:
        """Answer an uploaded image against the map; the Localizer is built on the first upload, and
        uploads are answered one at a time."""
        settings = self.store.settings
        try:
            image = to_working(decode_image(data, name), (settings.width, settings.height))
        except BadFrameError as exc:
            self.query_status.content = f"Cannot use the upload: {_md(exc)}"
            return None
        with self._upload_lock:
            try:
                if self._localizer is None:
                    self.query_status.content = f"Loading the models to answer {_md(name)}…"
                    self._localizer = Localizer(self.store, self.query)
                result = self._localizer.localize(image, keep_matches=True)
            except VprdbError as exc:
                self.query_status.content = f"Cannot answer the upload: {_md(exc)}"
                return None
            self.show_query(name, image, result, self._localizer)
        return result


PORT_SCAN = 100  # ports tried after a busy one, as viser would (it tries on, past 65535, then hangs)
START_TIMEOUT_S = 60.0


def listen_port(host: str, port: int) -> int:
    """The port the view will listen on: `port` when free, else the next free one; 0: any free port.

    Checked here with a socket of our own, because viser reports no failure to bind: past 65535 its
    thread dies and the caller waits forever, and an address that is not this machine's is tried on
    1000 ports before that.
    """
    if not isinstance(port, int) or not 0 <= port <= 65535:
        raise VprdbError(f"port {port} is outside 0..65535 (0 picks any free port)")
    try:
        family, _, _, _, address = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)[0]
    except (OSError, UnicodeError) as e:
        reason = getattr(e, "strerror", None) or e
        raise VprdbError(f"host {host!r}: cannot listen there ({reason})") from None
    last = min(port + PORT_SCAN, 65536) if port else 1
    for candidate in range(port, last):
        with socket.socket(family, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server's own socket
            try:
                probe.bind((address[0], candidate))
            except OSError as e:
                if e.errno == errno.EADDRINUSE:
                    continue
                raise VprdbError(f"cannot listen on {host} port {candidate} ({e.strerror or e})") from None
            return probe.getsockname()[1]
    raise VprdbError(
        f"ports {port}..{last - 1} of {host} are all in use; choose another with --port (0: any free one)"
    )


def _start_server(host: str, port: int) -> viser.ViserServer:
    """viser's server, started in a thread of its own so that a start that never ends is an error."""
    started: list = []

    def start() -> None:
        try:
            with redirect_stdout(sys.stderr):  # viser prints its address; stdout carries JSON lines
                started.append(viser.ViserServer(host=host, port=port, label="vprdb", verbose=False))
        except Exception as e:  # reported in the caller's thread
            started.append(e)

    thread = threading.Thread(target=start, name="viser-start", daemon=True)
    thread.start()
    thread.join(START_TIMEOUT_S)
    if not started:
        raise VprdbError(f"the web view did not start on {host} port {port} within {START_TIMEOUT_S:.0f} s")
    if isinstance(started[0], Exception):
        raise VprdbError(f"the web view did not start on {host} port {port} ({started[0]})")
    return started[0]


class LiveView:
    """The live view of `vprdb query --view`: a `MapViewer` inside the query process, fed every result.

    The query process already holds the map open read-only, so the view reads the same map with no
    second channel to a separate server; it lives as long as the query runs (`--follow` keeps it up).
    If the port is taken (say by a `vprdb serve`), the next free one is taken: see `url`.
    """

    def __init__(self, store: MapStore, port: int = 8080, host: str = "127.0.0.1") -> None:
        self.viewer = MapViewer(store, host=host, port=port)

    @property
    def url(self) -> str:
        return self.viewer.url

    def show_query(self, frame: Frame, result: QueryResult, localizer: Localizer) -> None:
        image, _ = prepare_frame(frame, localizer.settings)
        if result.matches is None and result.candidates:  # `vprdb query` keeps no matches: redo the best
            pid = result.best.place_id
            features, match = localizer.rematch(image, pid)
            result = dataclasses.replace(result, features=features, matches={pid: match})
        self.viewer.show_query(frame.name, image, result, localizer)

    def close(self) -> None:
        self.viewer.stop()


def serve(
    target: str,
    host: str = "127.0.0.1",
    port: int = 8080,
    block: bool = True,
    query: QuerySettings | None = None,
) -> MapViewer:
    """`vprdb serve`: open the map read-only and serve the view; blocks until Ctrl-C unless told not to.

    `query` sets how uploaded images are answered (default: the paper's ES+PS, C=20).
    """
    store = MapStore.open(target, readonly=True)
    try:
        viewer = MapViewer(store, host=host, port=port, query=query or QuerySettings(), owns_store=True)
    except BaseException:
        store.close()
        raise
    if block:
        viewer.wait_for_ctrl_c()
    return viewer
