"""Real data: the GardensPoint walking traverses (skipped when they are absent; see tests/datapaths.py)."""

from __future__ import annotations

import csv
import json

import pytest
from conftest import need_gardens, run_cli

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def gardens(tmp_path_factory):
    root = need_gardens()
    tmp = tmp_path_factory.mktemp("gardens")
    gt = tmp / "gt.csv"
    with gt.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["query_image", "reference_index"])
        writer.writerows([f"Image{i:03d}.jpg", i] for i in range(200))
    return root, tmp, gt


@pytest.fixture(scope="module")
def day_left_map(gardens):
    """The reference traverse ingested once; both tests read it (an ingest is half a minute)."""
    root, tmp, _ = gardens
    path = tmp / "day_left.vprdb"
    run_cli("ingest", str(path), str(root / "reference"), "--traverse", "day_left", "--frame-positions")
    return path


def test_the_reference_traverse_ingests_into_200_places_with_consistent_utility(day_left_map):
    info = json.loads(run_cli("info", str(day_left_map), "--json").stdout)
    assert info["places"] == 200
    assert info["traverses"][0]["places"] == 200
    assert info["clusters_per_place"] > 14  # on GardensPoint ~15.9 of the 16 clusters appear in a 30x40 map
    check = json.loads(run_cli("utility", str(day_left_map), "--json", "--recompute", "--check").stdout)
    assert check["max_relative_difference"] < 1e-6


def test_vanilla_matching_beats_global_retrieval_day_left_to_night(gardens, day_left_map):
    # the held-out pair, a day-to-night and a lateral change at once: retrieval alone gets about 44% of
    # the night frames, vanilla matching about 84% (README)
    root, _, gt = gardens
    proc = run_cli(
        "eval",
        str(day_left_map),
        str(root / "query"),
        "--gt",
        str(gt),
        "--tolerance",
        "2",
        "--modes",
        "vanilla",
        "--every",
        "4",
        "--json",
    )
    rows = {r["mode"]: r for r in json.loads(proc.stdout)["rows"]}
    assert rows["vanilla"]["recall@1"] > rows["global"]["recall@1"] + 0.1
