"""Standard VPR dataset layouts read as they are: VPR-methods file names, VPR-Bench's ground truth, and
GT CSVs that list several positives per query."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from conftest import run_cli
from datasetfiles import (
    STEP_M,
    UTM_EAST,
    UTM_NORTH,
    utm_name,
    write_positives_csv,
    write_vpr_bench,
    write_vpr_methods,
)
from framefiles import write

from vprdb.errors import VprdbError
from vprdb.evaluate import Correctness, load_ground_truth
from vprdb.sources import detect_format, open_source, utm_position
from vprdb.store import MapStore

# --- VPR-methods file names ------------------------------------------------------------------------


def test_a_vpr_methods_name_gives_its_utm_position_and_empty_fields_are_allowed():
    assert utm_position("@500010.5@4100000.25@33@T@37.0@15.0@pano@@@@@@@@.jpg") == (500010.5, 4100000.25)
    assert utm_position("queries/@1@2@@@@@@@@@@@@@.jpg") == (1.0, 2.0)
    assert utm_position("frame_0001.jpg") is None
    assert utm_position("@east@north@@@.jpg") is None


def test_a_folder_of_utm_names_is_detected_and_read_with_positions(tmp_path):
    for i in range(3):
        write(tmp_path / "database" / utm_name(i), seed=i)
    write(tmp_path / "database" / "stray.jpg")
    assert detect_format(tmp_path / "database") == "vpr-methods"
    frames = list(open_source(tmp_path / "database", layout="auto"))
    good = [f for f in frames if f.error is None]
    assert [(f.x, f.y) for f in good] == [(UTM_EAST + STEP_M * i, UTM_NORTH) for i in range(3)]
    (bad,) = [f for f in frames if f.error is not None]
    assert bad.name == "stray.jpg" and "carries no UTM position" in bad.error


def test_plain_folders_stay_plain_and_an_unknown_format_is_refused(tmp_path):
    write(tmp_path / "imgs" / "frame_0000.jpg")
    assert detect_format(tmp_path / "imgs") == "plain"
    assert open_source(tmp_path / "imgs", layout="auto").__next__().x is None
    with pytest.raises(VprdbError, match="unknown --format 'kitti'"):
        detect_format(tmp_path / "imgs", "kitti")
    with pytest.raises(VprdbError, match="vpr-methods layout takes positions from image file names"):
        open_source(tmp_path / "imgs" / "frame_0000.jpg", layout="vpr-methods", positions="p.csv")


def test_vpr_methods_queries_are_their_own_ground_truth_with_25_m_positives(tmp_path):
    for i in (0, 4):
        write(tmp_path / "queries" / utm_name(i), seed=i)
    truth = load_ground_truth(None, tmp_path / "queries")
    assert truth.kind == "metric" and truth.tolerance == 25.0
    assert np.allclose(truth.target(utm_name(4)), [UTM_EAST + 4 * STEP_M, UTM_NORTH])
    write(tmp_path / "plain" / "a.jpg")
    with pytest.raises(VprdbError, match="plain: no ground truth"):
        load_ground_truth(None, tmp_path / "plain")
    with pytest.raises(VprdbError, match="no image file name carries a UTM position"):
        load_ground_truth(None, tmp_path / "plain", "vpr-methods")


# --- VPR-Bench ----------------------------------------------------------------------------------------


def _bench(tmp_path, rows) -> np.ndarray:
    for i in range(12):  # 0.jpg .. 11.jpg: natural order puts 2.jpg before 10.jpg
        write(tmp_path / "query" / f"{i}.jpg", seed=i)
        write(tmp_path / "ref" / f"{i}.jpg", seed=i)
    table = np.empty((len(rows), 2), dtype=object)
    for k, (q, positives) in enumerate(rows):
        table[k, 0], table[k, 1] = q, positives
    np.save(tmp_path / "ground_truth_new.npy", table, allow_pickle=True)
    return table


def test_vpr_bench_ground_truth_lists_positives_by_natural_query_order(tmp_path):
    _bench(tmp_path, [(2, [2, 3]), (10, [10]), (11, [])])
    assert detect_format(tmp_path / "query") == "vpr-bench"
    for gt in (tmp_path / "ground_truth_new.npy", None):  # named, or found beside the query folder
        truth = load_ground_truth(gt, tmp_path / "query")
        assert truth.kind == "index" and truth.tolerance == 0.0
        assert truth.target("2.jpg").tolist() == [2, 3]
        assert truth.target("10.jpg").tolist() == [10]
        assert truth.target("11.jpg").tolist() == []
        assert truth.target("1.jpg") is None


def test_a_bad_vpr_bench_file_is_one_line_naming_it(tmp_path):
    _bench(tmp_path, [(12, [0])])
    with pytest.raises(VprdbError, match=r"ground_truth_new.npy: row 0 names query 12, but .* has 12 images"):
        load_ground_truth(tmp_path / "ground_truth_new.npy", tmp_path / "query")
    (tmp_path / "broken.npy").write_bytes(b"not numpy")
    with pytest.raises(VprdbError, match=r"broken.npy: not a readable .npy file"):
        load_ground_truth(tmp_path / "broken.npy", tmp_path / "query")
    with pytest.raises(VprdbError, match="needs the query folder"):
        load_ground_truth(tmp_path / "ground_truth_new.npy", tmp_path / "query" / "0.jpg")


# --- GT CSV with several positives ----------------------------------------------------------------


def test_a_csv_column_lists_several_positives_per_query(tmp_path):
    path = write_positives_csv(tmp_path / "gt.csv", {"q0.jpg": [0, 1, 5], "q1.jpg": []})
    truth = load_ground_truth(path)
    assert truth.tolerance == 0.0
    assert truth.target("q0.jpg").tolist() == [0, 1, 5] and truth.target("q1.jpg").tolist() == []
    (tmp_path / "bad.csv").write_text("query_image,reference_indices\nq0.jpg,1 two\n")
    with pytest.raises(VprdbError, match="bad.csv: line 2: reference_indices must be integers"):
        load_ground_truth(tmp_path / "bad.csv")


# --- one command each ---------------------------------------------------------------------------------


@pytest.mark.slow  # two CLI processes that load the networks
def test_a_vpr_methods_dataset_ingests_and_evaluates_with_no_hand_written_file(tmp_path, one_torch_thread):
    data = write_vpr_methods(tmp_path / "dataset", frames=6)
    path = tmp_path / "utm.vprdb"
    run_cli("ingest", str(path), str(data.reference), "--traverse", "db")
    with MapStore.open(path, readonly=True) as store:
        assert store.settings.position_kind == "metres" and store.settings.positive_radius == 25.0
        positions = store.utility_rows(slices=False).positions
    assert np.allclose(positions, [(UTM_EAST + STEP_M * i, UTM_NORTH) for i in range(6)])
    files = {k: tmp_path / f"{k}" for k in ("pr.png", "recall.png", "per_query.csv")}
    out = run_cli(
        "eval", str(path), str(data.query), "--json", "--modes", "vanilla", "--top-c", "3", "--sequence",
        "--pr-png", str(files["pr.png"]), "--recall-png", str(files["recall.png"]),
        "--per-query-csv", str(files["per_query.csv"]),
    )  # fmt: skip
    report = json.loads(out.stdout)
    assert report["queries"] == 6 and report["tolerance"] == 25.0
    vanilla = report["rows"][1]
    assert vanilla["recall@1"] >= 0.8
    assert 0 < vanilla["pr_auc"] <= 1 and 0 <= vanilla["recall@100p"] <= vanilla["recall@1"]
    assert "frames/s" in out.stderr and "confidence for 99%P" in out.stderr
    for name in ("pr.png", "recall.png"):
        assert files[name].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lines = list(csv.DictReader(files["per_query.csv"].open()))
    assert len(lines) == 18 and {r["mode"] for r in lines} == {"global", "vanilla", "vanilla +seq"}
    filtered = [r for r in lines if r["mode"] == "vanilla +seq"]
    assert [r["query"] for r in filtered] == [r["query"] for r in lines if r["mode"] == "vanilla"]
    sequence_row = next(r for r in report["rows"] if r["sequence"])
    assert sum(r["correct"] == "1" for r in filtered) == round(6 * sequence_row["recall@1"])
    assert all(r["score"] == "" and 0 <= float(r["confidence"]) <= 1 for r in filtered)
    for r in lines:
        east = float(r["query"].split("@")[1])  # the query's place in the synthetic street
        if r["correct"] == "1":
            assert r["first_correct_rank"] == "1" and r["answer_traverse"] == "db"
            assert abs(int(r["answer_index"]) * STEP_M - (east - UTM_EAST)) <= 25


@pytest.mark.slow  # builds a map and loads the networks
def test_a_vpr_bench_dataset_scores_each_query_against_its_listed_positives(tmp_path):
    from vprdb.config import map_settings
    from vprdb.evaluate import evaluate_source
    from vprdb.pipeline import Ingestor

    data = write_vpr_bench(tmp_path / "bench", frames=6)
    rows = np.load(data.root / "ground_truth_new.npy", allow_pickle=True)
    rows[5, 1] = []  # the last query's place is not in the reference: no answer can be right
    np.save(data.root / "ground_truth_new.npy", rows, allow_pickle=True)
    path = tmp_path / "bench.vprdb"
    with MapStore.create(path, map_settings(position_kind="frames", max_keypoints=256)) as store:
        Ingestor(store).run(open_source(data.reference, layout="auto"), "ref")
    report, tol = evaluate_source(
        str(path), str(data.query), data.root / "ground_truth_new.npy", modes=["vanilla"], top_c=3
    )
    assert tol == 0.0 and report.queries == 6
    vanilla = report.traces[("mnn-ransac", "vanilla", None)]
    assert [t.name for t in vanilla] == [f"{i}.jpg" for i in range(6)]
    assert report.rows[1].recall[1] <= 5 / 6 and report.rows[1].recall[1] >= 3 / 6
    with MapStore.open(path, readonly=True) as store:
        ids = store.utility_rows(slices=False).place_ids  # in reference order
        truth = load_ground_truth(None, data.query)  # found beside the query folder
        exact, widened = (Correctness(store, truth, t, None) for t in (0.0, 1.0))
        assert exact.flags(truth.target("2.jpg"), ids).tolist() == [0, 0, 1, 1, 0, 0]
        assert widened.flags(truth.target("2.jpg"), ids).tolist() == [0, 1, 1, 1, 1, 0]
        assert not widened.flags(truth.target("5.jpg"), ids).any()
