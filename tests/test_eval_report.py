"""`vprdb eval --report DIR`: the worst queries as image strips a person reads without a server."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest
from conftest import run_cli

from vprdb import overlays
from vprdb.errors import VprdbError
from vprdb.evaluate import FailureReport, QueryTrace, worst_queries
from vprdb.evaluate.failures import PANEL_WIDTH

GAP = overlays.default_conf["gap"]


def shifted_truth(street, path, shift: int = 12):
    """The street's ground truth with every query sent `shift` places along: most answers turn wrong."""
    rows = list(csv.DictReader(street.ground_truth.open()))
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(("query_image", "reference_index"))
        for row in rows:
            writer.writerow((row["query_image"], (int(row["reference_index"]) + shift) % len(rows)))
    return path


def test_the_worst_are_wrong_answers_whose_first_correct_candidate_ranks_deepest():
    flags = [[1, 0, 0], [0, 1, 0], [0, 0, 0], [0, 0, 1], [0, 0, 1], [0, 1, 0]]
    scores = [0.9, 0.5, 0.1, 0.2, 0.7, 0.8]
    traces = [QueryTrace(f"q{i}", np.arange(3), np.array([s, 0, 0])) for i, s in enumerate(scores)]
    order = worst_queries(traces, [np.array(f, bool) for f in flags], count=10)
    assert order == [
        2,
        4,
        3,
        5,
        1,
    ]  # none in the shortlist; rank 3 (surer mistake first); rank 2; right left out
    assert worst_queries(traces, [np.array(f, bool) for f in flags], count=2) == [2, 4]


@pytest.mark.slow  # one eval process that loads the networks
def test_eval_report_writes_three_panel_strips_of_the_worst_queries_and_lists_them(
    street_map, street, tmp_path
):
    truth = shifted_truth(street, tmp_path / "shifted.csv")
    folder = tmp_path / "report"
    common = ("eval", str(street_map), str(street.query), "--gt", str(truth), "--tolerance", "0")
    proc = run_cli(
        *common,
        "--modes",
        "vanilla",
        "--top-c",
        "3",
        "--every",
        "2",
        "--report",
        str(folder),
        "--report-count",
        "4",
    )
    lines = list(csv.DictReader((folder / "index.csv").open()))
    assert len(lines) == 4 and "4 strips of wrong answers" in proc.stderr
    assert [int(line["rank"]) for line in lines] == [1, 2, 3, 4]
    depth = [4 if line["correct_rank"] == "" else int(line["correct_rank"]) for line in lines]
    assert depth == sorted(depth, reverse=True)  # worst first
    page = (folder / "index.html").read_text()
    panel_height = PANEL_WIDTH * 480 // 640
    for line in lines:
        assert line["answer_place"] != line["correct_place"] and line["correct_place"] != ""
        assert line["query"] in page and f'src="{line["strip"]}"' in page
        strip = cv2.imread(str(folder / line["strip"]))
        assert strip is not None, f"{line['strip']} does not decode"
        assert strip.shape == (panel_height + 24, 3 * PANEL_WIDTH + 2 * GAP, 3)  # caption + three panels
        rgb = strip[..., ::-1]
        for colour, inliers, panel in (
            (overlays.RED, "answer_inliers", 0),
            (overlays.GREEN, "correct_inliers", 2),
        ):
            x0 = panel * (PANEL_WIDTH + GAP)
            drawn = np.all(rgb[24:, x0 : x0 + PANEL_WIDTH] == colour, axis=2).sum()
            assert (drawn > 0) == (int(line[inliers]) > 0), f"{line['strip']}: {inliers} lines"


def test_report_options_are_refused_before_any_work(street_map, street, tmp_path):
    with pytest.raises(VprdbError, match="--report-count must be >= 1"):
        FailureReport(tmp_path / "r", count=0)
    (tmp_path / "file").write_text("")
    with pytest.raises(VprdbError, match="is a file; give a folder"):
        FailureReport(tmp_path / "file")
    with pytest.raises(VprdbError, match="--report-mode ps: not among the evaluated modes"):
        FailureReport(tmp_path / "r", mode="ps").pick_mode(["vanilla", "es+ps"])
    with pytest.raises(VprdbError, match="evaluate one of vanilla, es, ps, es[+]ps"):
        FailureReport(tmp_path / "r").pick_mode(["clusters"])
    assert FailureReport(tmp_path / "r").pick_mode(["vanilla", "es+ps"]) == "es+ps"  # what query answers
    assert FailureReport(tmp_path / "r").pick_mode(["vanilla", "es"]) == "vanilla"
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "index.csv").write_text("rank\n")
    common = ("eval", str(street_map), str(street.query), "--gt", str(street.ground_truth))
    again = run_cli(*common, "--report", str(tmp_path / "old"), check=False)
    assert again.returncode == 1 and "index.csv already exists; add --force" in again.stderr
    assert len(again.stderr.strip().splitlines()) == 1
