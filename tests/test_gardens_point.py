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


def test_the_reference_traverse_ingests_into_200_places_with_consistent_utility(gardens):
    root, tmp, _ = gardens
    path = tmp / "day_left.vprdb"
    run_cli("ingest", str(path), str(root / "reference"), "--traverse", "day_left", "--frame-positions")
    info = json.loads(run_cli("info", str(path), "--json").stdout)
    assert info["places"] == 200
    assert info["traverses"][0]["places"] == 200
    assert info["clusters_per_place"] > 14  # on GardensPoint ~15.9 of the 16 clusters appear in a 30x40 map
    check = json.loads(run_cli("utility", str(path), "--json", "--recompute", "--check").stdout)
    assert check["max_relative_difference"] < 1e-6


def test_vanilla_matching_beats_global_retrieval_day_right_to_night(gardens):
    root, tmp, gt = gardens
    path = tmp / "day_right.vprdb"
    run_cli("ingest", str(path), str(root / "day_right"), "--traverse", "day_right", "--frame-positions")
    proc = run_cli(
        "eval",
        str(path),
        str(root / "query"),
        "--gt",
        str(gt),
        "--tolerance",
        "2",
        "--modes",
        "vanilla",
        "--every",
        "2",
        "--json",
    )
    rows = {r["mode"]: r for r in json.loads(proc.stdout)["rows"]}
    assert rows["vanilla"]["recall@1"] > rows["global"]["recall@1"] + 0.1
