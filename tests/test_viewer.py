"""The web view's handlers, driven through viser without a browser, on a small real synthetic map."""

from __future__ import annotations

import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import REPO

from vprdb import overlays
from vprdb.config import QuerySettings, map_settings
from vprdb.errors import VprdbError
from vprdb.pipeline import Localizer
from vprdb.render import render_place, write_png
from vprdb.sources import open_source
from vprdb.store import MapStore
from vprdb.viewer import LiveView, MapViewer

FRAMES = 12


@pytest.fixture(scope="module")
def store(small_map):
    with MapStore.open(small_map, readonly=True) as s:
        yield s


@pytest.fixture
def viewer(store):
    v = MapViewer(store, port=0)
    yield v
    v.stop()


@pytest.fixture(scope="module")
def localizer(store):
    loc = Localizer(store, QuerySettings(mode="vanilla", top_c=5))
    yield loc
    loc.close()


def query_bytes(small_map: Path, index: int) -> bytes:
    return (small_map.parent / "query" / f"frame_{index:04d}.jpg").read_bytes()


def query_image(small_map: Path, index: int) -> np.ndarray:
    return cv2.cvtColor(
        cv2.imread(str(small_map.parent / "query" / f"frame_{index:04d}.jpg")), cv2.COLOR_BGR2RGB
    )


def test_the_viewer_opens_on_the_first_place_of_the_first_traverse(viewer, store):
    first = viewer.places["reference"][0]
    assert viewer.traverse.value == "reference" and viewer.current == first
    assert viewer.place.max == FRAMES - 1
    assert f"**Place {first}**" in viewer.place_info.content
    assert viewer.place_image.image.shape == (480, 640, 3)
    assert viewer.selected.visible


def test_moving_the_place_slider_shows_that_place_and_highlights_it(viewer, store):
    before = viewer.place_image.image.copy()
    viewer.place.value = 5  # as the page does: the slider's update handler runs
    pid = viewer.places["reference"][5]
    assert viewer.current == pid
    assert f"**Place {pid}**" in viewer.place_info.content and "frame 5" in viewer.place_info.content
    assert not np.array_equal(before, viewer.place_image.image)
    assert np.allclose(viewer.selected.position, viewer.points[viewer.view.row[pid]])


def test_the_overlay_dropdown_switches_the_place_image(viewer, store):
    pid = viewer.places["reference"][3]
    viewer.select_place(pid)
    assert viewer.place.value == 3
    for overlay in ("clusters", "ps", "image"):
        viewer.overlay.value = overlay
        assert np.array_equal(viewer.place_image.image, render_place(store, pid, overlay))
        assert f"overlay: {overlay}" in viewer.place_info.content


def test_the_selection_mode_recolours_the_trajectory_and_recounts_kept_keypoints(viewer, store):
    viewer.mode.value = "vanilla"
    all_kept = overlays.colour_scale(np.ones(1), cv2.COLORMAP_VIRIDIS)[0]
    assert (viewer.clouds["reference"].colors == all_kept).all()
    assert "(100%)" in viewer.place_info.content
    viewer.mode.value = "es"
    fractions = viewer.clouds["reference"].colors
    kept = viewer.renderer.kept_clusters(viewer.current, "es")
    assert kept.sum() < len(kept), "this map's ES bins keep every cluster; the test needs a low bin"
    assert not (fractions == all_kept).all()
    assert "under es " in viewer.place_info.content


def test_show_query_fills_the_query_panel(viewer, store, small_map, localizer):
    image = query_image(small_map, 4)
    result = localizer.localize(image, keep_matches=True)
    viewer.show_query("frame_0004.jpg", image, result, localizer)
    best = result.best
    assert f"**place {best.place_id}**" in viewer.query_status.content
    assert "frame\\_0004\\.jpg" in viewer.query_status.content  # markdown-escaped name
    table = viewer.candidates.content.splitlines()
    rows = [line for line in table if line.startswith("| ") and "rank" not in line]
    assert len(rows) == len(result.candidates) == 5
    assert rows[0].startswith(f"| 1 | {best.place_id} | reference |")
    assert viewer.query_image.visible and viewer.match_image.visible and viewer.kept_image.visible
    assert viewer.match_image.image.shape == (24 + 480, 2 * 640 + 8, 3)
    assert best.inliers > 0
    lines = viewer.match_image.image[24:].astype(int)
    green = (lines[..., 1] > lines[..., 0] + 100) & (lines[..., 1] > lines[..., 2] + 100)
    assert green[:, 640:648].any(), "no inlier line crosses from the query to the reference"
    assert np.allclose(viewer.query_marker.position, viewer.points[viewer.view.row[best.place_id]])


def test_a_result_shown_under_other_kept_clusters_draws_no_misleading_lines(viewer, small_map, localizer):
    image = query_image(small_map, 4)
    result = localizer.localize(image, keep_matches=True)  # matched with vanilla: every keypoint
    viewer.show_query("frame_0004.jpg", image, result)  # shown under the viewer's own es+ps
    gap = viewer.match_image.image[24:, 640:648].astype(int)
    assert not ((gap[..., 1] > gap[..., 0] + 100) & (gap[..., 1] > gap[..., 2] + 100)).any()
    assert viewer.kept_image.visible


def test_an_uploaded_image_is_answered_against_the_map(viewer, small_map):
    result = viewer.query_upload("frame_0007.jpg", query_bytes(small_map, 7))
    assert result is not None and result.candidates
    assert f"**place {result.best.place_id}**" in viewer.query_status.content
    assert viewer.last_query is result and viewer.match_image.visible


def test_an_unreadable_upload_says_why_and_runs_no_query(viewer):
    assert viewer.query_upload("notes.txt", b"just some text, not an image") is None
    assert viewer.query_status.content.startswith("Cannot use the upload: notes\\.txt")
    assert viewer._localizer is None and not viewer.query_image.visible


def test_the_live_view_draws_matches_for_results_localized_without_them(store, small_map, localizer):
    frame = next(f for f in open_source(str(small_map.parent / "query")) if f.index == 2)
    image = query_image(small_map, 2)
    result = localizer.localize(image)  # as `vprdb query` does: no matches kept
    assert result.matches is None
    live = LiveView(store, port=0)
    try:
        live.show_query(frame, result, localizer)
        assert live.url.startswith("http://127.0.0.1:")
        assert "inliers" in live.viewer.query_status.content and live.viewer.match_image.visible
        assert live.viewer.last_query.matches is not None
    finally:
        live.close()


def test_the_server_binds_loopback_and_serves_no_files_from_disk(viewer, small_map):
    assert viewer.server.get_host() == "127.0.0.1"
    with urllib.request.urlopen(viewer.url + "/", timeout=10) as response:
        assert b"<html" in response.read().lower()
    for path in ("/../../../etc/passwd", "/%2e%2e/%2e%2e/etc/passwd", f"/{small_map}", "/street.vprdb"):
        with pytest.raises(urllib.error.HTTPError) as info:
            urllib.request.urlopen(viewer.url + path, timeout=10)
        info.value.close()
        assert info.value.code in (403, 404), path


def test_starting_a_viewer_prints_nothing_on_stdout(store, capsys):
    v = MapViewer(store, port=0)
    v.stop()
    captured = capsys.readouterr()
    assert captured.out == "", "stdout carries `vprdb query` JSON lines; viser's banner must go to stderr"
    assert "viser" in captured.err


def test_an_empty_map_shows_a_hint_instead_of_a_place_browser(tmp_path):
    with MapStore.create(tmp_path / "empty.vprdb", map_settings()) as store:
        v = MapViewer(store, port=0)
        try:
            assert "no places yet" in v.place_info.content
            assert v.current is None and v.clouds == {}
        finally:
            v.stop()


def test_render_writes_each_overlay_as_a_png(store, tmp_path):
    pid = int(store.utility_rows().place_ids[2])
    for overlay in ("es", "ps", "keypoints", "clusters"):
        out = write_png(tmp_path / f"{overlay}.png", render_place(store, pid, overlay))
        image = cv2.imread(str(out))
        assert image.shape == (480, 640, 3) and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    es = render_place(store, pid, "es")
    assert not np.array_equal(es, render_place(store, pid, "image"))


def test_render_names_a_bad_overlay_or_place(store):
    pid = int(store.utility_rows().place_ids[0])
    with pytest.raises(VprdbError, match="unknown overlay 'heat'"):
        render_place(store, pid, "heat")
    with pytest.raises(VprdbError, match="no place with id 9999"):
        render_place(store, 9999, "es")


def test_vprdb_render_runs_without_viser_or_torch(store, small_map, tmp_path):
    pid = int(store.utility_rows().place_ids[1])
    out = tmp_path / "place.png"
    blocked = (  # None in sys.modules makes every import of that name fail
        "import sys; sys.modules['viser'] = sys.modules['torch'] = None; from vprdb.cli import app; app()"
    )
    run = subprocess.run(
        [sys.executable, "-c", blocked, "render", str(small_map), "--place", str(pid), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert run.returncode == 0, run.stderr
    written = cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB)
    assert np.array_equal(written, render_place(store, pid, "es"))
