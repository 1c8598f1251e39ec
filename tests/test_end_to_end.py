"""The user's story on a synthetic street: ingest a traverse, stream queries, evaluate, inspect utility."""

from __future__ import annotations

import csv
import json
import math
import shutil

from conftest import run_cli

STAGES = {"decode", "global", "local", "retrieve", "track", "load", "match", "score", "total"}


def test_info_shows_the_ingested_traverse(street_map):
    data = json.loads(run_cli("info", str(street_map), "--json").stdout)
    assert data["places"] == 24
    assert data["traverses"] == [
        {
            "name": "reference",
            "places": 24,
            "conditions": "",
            "created_at": data["traverses"][0]["created_at"],
        }
    ]
    assert data["settings"]["encoder"] == "effnet-lite0-vlad"
    assert data["settings"]["num_clusters"] == 16
    assert data["clusters_per_place"] > 8


def test_query_from_a_pipe_gives_one_json_line_per_frame_and_survives_a_bad_one(street_map, street, tmp_path):
    frames = sorted(street.query.glob("*.jpg"))[:4]
    bad = tmp_path / "broken.jpg"
    bad.write_text("not an image")
    paths = [str(frames[0]), str(bad), *map(str, frames[1:])]
    proc = run_cli("query", str(street_map), "-", "--top", input="\n".join(paths) + "\n")
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(lines) == 5
    assert lines[1]["frame"].endswith("broken.jpg") and "not an image" in lines[1]["error"]
    for line in (lines[0], *lines[2:]):
        assert set(line["timings_ms"]) == STAGES
        assert set(line["place"]) == {"id", "traverse", "seq_index", "x", "y"}
        assert line["place"]["traverse"] == "reference"
        assert 0 <= line["paper_score"] <= 1 and line["inliers"] >= 0
        assert 0 <= line["confidence"] <= 1
        assert len(line["top"]) == 20
        assert [c["score"] for c in line["top"]] == sorted((c["score"] for c in line["top"]), reverse=True)


def test_query_of_a_folder_localizes_most_frames_near_their_place(street_map, street):
    proc = run_cli("query", str(street_map), str(street.query), "--mode", "es+ps")
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(lines) == 24
    correct = sum(abs(line["place"]["seq_index"] - i) <= 2 for i, line in enumerate(lines))
    assert correct >= 18, f"only {correct}/24 query frames within 2 frames of their place"


def test_query_with_sequence_follows_the_stream_and_takes_its_settings_by_name(street_map, street):
    frames = sorted(street.query.glob("*.jpg"))[:12]
    proc = run_cli(
        "query",
        str(street_map),
        "-",
        "--sequence",
        "--jump-probability",
        "0.1",
        "--top-c",
        "5",
        input="\n".join(map(str, frames)) + "\n",
    )
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    steps = [line["sequence"] for line in lines]
    assert len(steps) == 12
    # an untrusted track answers what the frame alone does (its fused top-1)
    untrusted = [line for line in lines if line["sequence"]["trusted"] == "frame"]
    assert untrusted and all(line["sequence"]["answer"] == line["place"] for line in untrusted)
    assert set(steps[0]) == {"place", "answer", "confidence", "mass", "speed", "trusted", "jumped", "reset"}
    assert all(0 <= s["confidence"] <= 1 for s in steps)
    # Settled, the track follows the stream. Its first frames do not count: five candidates of a
    # 24-place street score alike, and the motion prior then places the belief's peak a few places on
    # (at places 8-11 for frames 1-3 with either verifier; the filter's start, not the stream's).
    answers = [s["answer"]["seq_index"] for s in steps]
    assert all(abs(a - i) <= 2 for i, a in enumerate(answers) if i >= 4), answers
    assert all(-3 <= s["speed"] <= 3 for s in steps)
    bad = run_cli(
        "query", str(street_map), str(frames[0]), "--sequence", "--jump-probability", "2", check=False
    )
    assert bad.returncode == 1 and "jump_probability=2.0" in bad.stderr


def test_eval_beats_chance_and_es_ps_keeps_fewer_descriptors(street_map, street):
    proc = run_cli(
        "eval",
        str(street_map),
        str(street.query),
        "--gt",
        str(street.ground_truth),
        "--tolerance",
        "2",
        "--modes",
        "vanilla,es,es+ps",
        "--top-c",
        "10",
        "--sequence",
        "--json",
    )
    data = json.loads(proc.stdout)
    rows = {(r["mode"], r["sequence"]): r for r in data["rows"]}
    assert set(rows) == {
        ("global", False),
        ("vanilla", False),
        ("es", False),
        ("es+ps", False),
        ("vanilla", True),
        ("es", True),
        ("es+ps", True),
    }
    assert data["queries"] == 24 and data["top_c"] == 10
    vanilla, esps = rows[("vanilla", False)], rows[("es+ps", False)]
    chance = 5 / 24
    assert vanilla["recall@1"] > 3 * chance
    assert esps["recall@1"] > 3 * chance
    assert vanilla["storage"] == 1.0 and esps["storage"] < 1.0  # ES+PS stores less than vanilla
    for r in rows.values():
        assert 0 <= r["recall@1"] <= r["recall@5"] <= r["recall@10"] <= r["recall@20"] <= 1
    for key in (("vanilla", False), ("vanilla", True)):  # the scale of query's per-frame confidence
        threshold = rows[key]["threshold@99p"]
        assert 0 < rows[key]["pr_auc"] <= 1 and (threshold is None or 0 <= threshold <= 1)


def test_eval_sweeps_the_top_x_values_asked_for(street_map, street):
    common = ("eval", str(street_map), str(street.query), "--gt", str(street.ground_truth), "--top-c", "5")
    proc = run_cli(*common, "--modes", "vanilla,es+ps", "--sweep-x", "2,5-6", "--sequence", "--json")
    sweep = json.loads(proc.stdout)["sweep"]
    assert [(r["mode"], r["top_x"], r["sequence"]) for r in sweep] == [
        (mode, x, seq) for x in (2, 5, 6) for mode, seq in (("es+ps", False), ("es+ps", True))
    ]
    storage = {r["top_x"]: r["storage"] for r in sweep}
    assert 0 < storage[2] < storage[5] <= storage[6] < 1
    assert "top-X sweep" in proc.stderr and "es+ps X=5 +seq" in proc.stderr
    bad = run_cli(*common, "--modes", "vanilla", "--sweep-x", "3", check=False)
    assert bad.returncode == 1 and "needs ps or es+ps" in bad.stderr
    bad = run_cli(*common, "--sweep-x", "0,40", check=False)
    assert bad.returncode == 1 and "1..16" in bad.stderr


def test_stored_utility_equals_a_batch_recompute(street_map):
    proc = run_cli("utility", str(street_map), "--json", "--recompute", "--check")
    data = json.loads(proc.stdout)
    assert data["max_relative_difference"] < 1e-6
    assert len(data["clusters"]) == 16 and {c["bin"] for c in data["clusters"]} == {"high", "low"}
    assert len(data["rankings"]) == 24


def test_reingesting_the_same_traverse_changes_nothing(street_map, street, tmp_path):
    copy = tmp_path / "copy.vprdb"
    shutil.copy(street_map, copy)
    proc = run_cli("ingest", str(copy), str(street.reference), "--traverse", "reference", "--frame-positions")
    assert "ingested 0, skipped 0, duplicates 24" in proc.stderr
    assert json.loads(run_cli("info", str(copy), "--json").stdout)["places"] == 24


def test_a_manifest_with_positions_builds_a_metric_map(street, tmp_path):
    path = tmp_path / "gps.vprdb"
    run_cli("ingest", str(path), str(street.reference / "positions.csv"), "--traverse", "gps", "--every", "3")
    data = json.loads(run_cli("info", str(path), "--json").stdout)
    assert data["settings"]["position_kind"] == "metres"
    assert data["places"] == 8


def test_eval_with_lat_lon_ground_truth_judges_in_the_maps_metres(street_map, street, tmp_path):
    """A GPS map evaluated with lat,lon ground truth: the targets are compared in the map's local metres,
    so the global row is the one the same frames give with their index ground truth."""
    from vprdb.synthetic import StreetConfig

    step = StreetConfig().step_m
    metres_per_degree = 111_320.0
    lat0, lon0 = 48.0, 11.0

    def latlon(x: float, y: float) -> tuple[float, float]:
        return lat0 + y / metres_per_degree, lon0 + x / (metres_per_degree * math.cos(math.radians(lat0)))

    with open(street.reference / "positions.csv") as f:
        rows = list(csv.DictReader(f))
    points = [latlon(float(r["x"]), float(r["y"])) for r in rows]
    positions = tmp_path / "gps.csv"
    positions.write_text(
        "path,lat,lon\n"
        + "".join(f"{street.reference / r['path']},{a},{b}\n" for r, (a, b) in zip(rows, points, strict=True))
    )
    gps_map = tmp_path / "gps.vprdb"
    run_cli("ingest", str(gps_map), str(positions), "--traverse", "reference", "--allow-outside")
    truth = tmp_path / "gt_latlon.csv"
    truth.write_text(
        "query_image,lat,lon\n"
        + "".join(f"{r['path']},{a},{b}\n" for r, (a, b) in zip(rows, points, strict=True))
    )

    def recall(map_path, gt, tolerance):
        proc = run_cli(
            "eval", str(map_path), str(street.query), "--gt", str(gt), "--tolerance", str(tolerance),
            "--modes", "vanilla", "--top-c", "10", "--sequence", "--json",
        )  # fmt: skip
        return {(r["mode"], r["sequence"]): r["recall@1"] for r in json.loads(proc.stdout)["rows"]}

    by_index = recall(street_map, street.ground_truth, 2)
    by_latlon = recall(gps_map, truth, 2 * step + 0.01)
    assert by_latlon[("global", False)] == by_index[("global", False)] > 3 * 5 / 24
    assert by_latlon[("vanilla", False)] > 3 * 5 / 24 and by_latlon[("vanilla", True)] > 3 * 5 / 24
