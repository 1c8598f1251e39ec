"""Shared fixtures: a small synthetic street (written once per session) and the real data when present."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from datapaths import GARDENS, REPO


def run_cli(
    *args: str, input: str | None = None, check: bool = True, timeout: float = 600
) -> subprocess.CompletedProcess:
    """Run `vprdb ...` as a user would: a fresh process, JSON on stdout, messages on stderr."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "vprdb", *args],
        input=input,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=REPO,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"vprdb {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr}")
    return proc


@pytest.fixture(scope="session")
def street(tmp_path_factory):
    """A 24-frame synthetic street: reference and query traverses and their ground truth."""
    from vprdb.synthetic import StreetConfig, write_demo

    return write_demo(tmp_path_factory.mktemp("street"), StreetConfig(seed=3, num_frames=24))


@pytest.fixture(scope="session")
def street_map(street, tmp_path_factory) -> Path:
    """A map built from the synthetic reference traverse by the CLI (read-only for the tests that use it)."""
    path = tmp_path_factory.mktemp("maps") / "street.vprdb"
    run_cli("ingest", str(path), str(street.reference), "--traverse", "reference", "--frame-positions")
    return path


@pytest.fixture(scope="session")
def small_map(tmp_path_factory) -> Path:
    """A 12-place synthetic street map with 512 keypoints a place, for the viewer and browser tests."""
    from vprdb.config import map_settings
    from vprdb.pipeline import Ingestor
    from vprdb.sources import open_source
    from vprdb.store import MapStore
    from vprdb.synthetic import StreetConfig, write_demo

    root = tmp_path_factory.mktemp("viewer-map")
    path = root / "street.vprdb"
    paths = write_demo(root, StreetConfig(num_frames=12))
    with MapStore.create(path, map_settings(position_kind="frames", max_keypoints=512)) as store:
        Ingestor(store).run(open_source(str(paths.reference)), "reference", "synthetic daylight")
    return path


@pytest.fixture(scope="module")
def one_torch_thread():
    """CLI children use one torch thread: with two spinning threads each, several processes on a 2-core CPU
    ran ingest ~30x slower (benchmarks/bench_concurrency.py --threads 2)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("OMP_NUM_THREADS", "1")
        yield


def need_gardens() -> Path:
    if not GARDENS.is_dir():
        pytest.skip(f"real data not present at {GARDENS}")
    return GARDENS
