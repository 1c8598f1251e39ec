"""The web view in a real browser: headless Chromium against a served synthetic map, kept off the network."""

from __future__ import annotations

import os
import re
import select
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import cv2
import pytest

from vprdb.config import QuerySettings
from vprdb.viewer import serve

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts" / "browser"
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    "--enable-unsafe-swiftshader",
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
    # viser's client builds the page from websocket messages after load; this budget of virtual time
    # lets it connect and render before the DOM is dumped (10 s was too short on a busy two-core CPU).
    "--virtual-time-budget=25000",
]
PANEL_LABELS = (
    "Place browser",
    "Traverse",
    "Overlay",
    "Selection mode",
    "Place image",
    "Map",
    "ES utility per cluster",
    "Query",
    "Upload a query image",
)

needs_chromium = pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason="Chromium is not installed (apt-get install -y chromium)"
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def page_text(dom: str) -> str:
    """The visible text of a dumped DOM (viser inlines megabytes of script and style)."""
    for tag in ("script", "style", "svg"):
        dom = re.sub(rf"<{tag}\b.*?</{tag}>", " ", dom, flags=re.S)
    return re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", dom))


def open_in_chromium(url: str, profile: Path, screenshot: Path) -> str:
    """Load the page once: its DOM text, and a 1600x1000 screenshot."""
    run = subprocess.run(
        [
            CHROMIUM,
            *CHROMIUM_FLAGS,
            f"--user-data-dir={profile}",
            "--window-size=1600,1000",
            f"--screenshot={screenshot}",
            "--dump-dom",
            url,
        ],
        capture_output=True,
        text=True,
        timeout=90,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    return page_text(run.stdout)


@needs_chromium
def test_the_page_shows_the_panels_and_a_query_pushed_to_the_server(small_map, tmp_path):
    viewer = serve(str(small_map), port=free_port(), block=False, query=QuerySettings(mode="ps", top_c=5))
    try:
        query = small_map.parent / "query" / "frame_0005.jpg"
        result = viewer.query_upload(query.name, query.read_bytes())  # what the page's upload runs
        assert result is not None and result.best.inliers > 0
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        shot = ARTIFACTS / "viewer.png"
        shot.unlink(missing_ok=True)
        # On a loaded two-core machine the DOM was once dumped connected but before the panels' messages
        # had rendered, within the virtual-time budget: a page that lacks them is loaded again (twice).
        for attempt in range(3):
            text = open_in_chromium(viewer.url, tmp_path / f"profile{attempt}", shot)
            missing = [label for label in PANEL_LABELS if label not in text]
            if not missing:
                break
    finally:
        viewer.stop()
    assert not missing, f"panel labels missing from the page: {missing}\n{text[:1500]}"
    assert "No query yet" not in text
    for shown in (
        "frame_0005.jpg",
        f"place {result.best.place_id}",
        "Top 5 candidates",
        "Best match (inliers)",
        "Candidate kept keypoints",
    ):
        assert shown in text, f"the pushed query is not on the page: {shown!r} missing"
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[:2] == (1000, 1600)
    assert float(image.std()) > 20, "the screenshot is blank"
    query_panel = image[:, :400]
    assert float(query_panel.std()) > 20, "the query panel is empty in the screenshot"


def wait_for_page(proc: subprocess.Popen, url: str, seconds: float = 60) -> bytes:
    """The page's HTML once the server answers; fails with its stderr if the process exits first."""
    deadline = time.monotonic() + seconds
    while True:
        if proc.poll() is not None:
            pytest.fail(f"`vprdb serve` exited ({proc.returncode}) before serving:\n{proc.stderr.read()}")
        try:
            with urllib.request.urlopen(url + "/", timeout=10) as response:
                return response.read()
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def wait_for_stderr(proc: subprocess.Popen, text: str, seconds: float = 60) -> str:
    """What the process wrote on stderr up to the line holding `text`; fails if it never comes."""
    deadline = time.monotonic() + seconds
    seen = b""
    while text.encode() not in seen:  # raw reads: a buffered readline would hide data from select
        remaining = deadline - time.monotonic()
        ready, _, _ = select.select([proc.stderr], [], [], max(remaining, 0))
        if not ready:
            pytest.fail(f"no {text!r} on stderr within {seconds} s:\n{seen.decode(errors='replace')}")
        chunk = os.read(proc.stderr.fileno(), 65536)
        if not chunk:
            pytest.fail(f"the process closed stderr before {text!r}:\n{seen.decode(errors='replace')}")
        seen += chunk
    return seen.decode()


def test_vprdb_serve_binds_loopback_and_stops_on_ctrl_c(small_map):
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = subprocess.Popen(
        [sys.executable, "-X", "faulthandler", "-m", "vprdb", "serve", str(small_map), "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # A run started in the background (`cmd &` in a script) inherits SIGINT ignored, and Python then
        # keeps it ignored; the user at a terminal this test stands for has the default.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        assert b"<html" in wait_for_page(proc, url).lower()
        # The page answers while the view still builds its panels; Ctrl-C then would be an interrupted
        # start (exit 130). The ready line comes once the view is whole.
        announced = wait_for_stderr(proc, "(Ctrl-C stops)")
        listening = subprocess.run(["ss", "-ltnH", f"sport = :{port}"], capture_output=True, text=True)
        if listening.returncode == 0:
            addresses = {line.split()[3] for line in listening.stdout.splitlines()}
            assert addresses == {f"127.0.0.1:{port}"}, addresses
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)  # -X faulthandler: every thread's traceback on stderr
            pytest.fail(f"the server did not stop within 60 s of Ctrl-C:\n{proc.communicate()[1]}")
        stderr = announced + proc.stderr.read()
        assert code == 0, stderr
        assert url in stderr, stderr
        assert proc.stdout.read() == "", "stdout carries JSON lines only; the server wrote on it"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_vprdb_serve_names_a_missing_map_in_one_line(tmp_path):
    run = subprocess.run(
        [sys.executable, "-m", "vprdb", "serve", str(tmp_path / "nope.vprdb")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode != 0
    assert "Traceback" not in run.stderr, run.stderr
    assert "nope.vprdb does not exist" in run.stderr.strip().splitlines()[-1]
