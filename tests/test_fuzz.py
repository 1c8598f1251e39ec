"""The fuzzing harness on a short budget (about 45 s): hostile image bytes, CSV tables, option values,
damaged map files, hostile sources and live sources that cannot open, drawn from fixed seeds and run
through `vprdb` in this process.

The rules each run must keep are in tests/fuzzing.py; `make fuzz` runs the same cases, and more kinds,
for minutes, each in a fresh process. A finding names the case's seed: `python -m benchmarks.fuzz
--kind KIND --seed SEED --cases 1` replays it.
"""

from __future__ import annotations

import random
import time
from pathlib import Path

import pytest
from fuzzing import (
    Run,
    World,
    check_case,
    csv_findings,
    damaged_map_case,
    eval_output_case,
    gt_case,
    image_findings,
    live_case,
    number_case,
    output_problems,
    run_in_process,
    source_case,
)
from mapcheck import SMALL, write_traverses

from vprdb.sources import open_source
from vprdb.store import MapStore

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    from vprdb.pipeline import Ingestor

    root = tmp_path_factory.mktemp("fuzz")
    route = Path(write_traverses(root, ["day"], frames=4)["day"])
    good = root / "good.vprdb"
    with MapStore.create(good, SMALL) as store:
        Ingestor(store).run(open_source(str(route)), "day")
    return World(root, good, route, sorted(route.glob("*.jpg")))


def within(budget_s: float, least: int, seeds: range):
    """Seeds in order while the budget lasts, at least `least` of them whatever the time."""
    start = time.monotonic()
    for n, seed in enumerate(seeds):
        if n >= least and time.monotonic() - start > budget_s:
            return
        yield seed


def test_hostile_image_bytes_decode_or_give_one_line():
    found = [
        f"seed {s}: {p}" for s in within(3, 200, range(10_000)) for p in image_findings(random.Random(s))
    ]
    assert found == []


def test_hostile_manifests_and_ground_truths_read_or_give_one_line(world):
    found = [
        f"seed {s}: {p}" for s in within(3, 100, range(10_000)) for p in csv_findings(random.Random(s), world)
    ]
    assert found == []


@pytest.mark.parametrize(
    ("kind", "make", "budget_s", "least"),
    [
        ("numbers", number_case, 8, 20),
        ("damaged", damaged_map_case, 10, 2),
        ("sources", source_case, 10, 4),
        ("gt", gt_case, 4, 1),
        ("live", live_case, 4, 8),
        ("eval-outputs", eval_output_case, 6, 4),
    ],
)
def test_hostile_runs_keep_every_rule(world, kind, make, budget_s, least):
    found, runs = [], 0
    for seed in within(budget_s, least, range(1_000)):
        cases = make(random.Random(seed), world, seed)
        for case in cases if isinstance(cases, list) else [cases]:
            found += [f"seed {seed}: {p}" for p in check_case(case, run_in_process)]
            runs += 1
    print(f"{kind}: {runs} runs")
    assert found == []


def test_a_decoder_line_is_a_finding_and_vprdb_quoting_its_reason_is_not():
    reason = "cannot decode PNG data (libpng error: Not enough image data)"

    def problems(stderr: str, code: int = 0) -> list[str]:
        return output_problems(Run(["vprdb"], code, "", stderr, 1.0), 60.0)

    assert problems(f"skipped a.jpg: {reason}\ningested 1, skipped 1\n") == []
    assert problems(f"error: a.jpg: {reason}\n", 1) == []
    raw = problems(f"libpng error: Not enough image data\nskipped a.jpg: {reason}\n")
    assert raw == ["another library's log line on stderr: libpng error: Not enough image data"]
