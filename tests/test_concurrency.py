"""Several field teams feed one map at once.

PostgreSQL: concurrent `vprdb ingest` processes of different traverses serialise on the map's write
lock, so no utility update is lost and the stored sums equal a batch recompute. DuckDB allows one
writer per file: a second one gets a one-line 'in use' error and the file stays whole.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, run_cli
from mapcheck import (
    create_small_map,
    map_problems,
    place_traverse_order,
    recompute_gap,
    traverse_counts,
    write_traverses,
)

from vprdb.store import MapStore
from vprdb.store.transfer import copy_map

pytest_plugins = ["pgserver"]
FRAMES = 6
TEAMS = [f"team{i}" for i in range(1, 5)]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def traverses(tmp_path_factory) -> dict[str, str]:
    return write_traverses(tmp_path_factory.mktemp("traverses"), ["first", *TEAMS], frames=FRAMES)


@pytest.fixture(scope="module")
def base_map(traverses, tmp_path_factory) -> str:
    """A DuckDB map whose vocabulary was fitted on a first traverse; each test copies it to PostgreSQL."""
    path = str(tmp_path_factory.mktemp("base") / "base.vprdb")
    create_small_map(path)
    run_cli("ingest", path, traverses["first"], "--traverse", "first", "--frame-positions")
    return path


def ingest_process(target: str, source: str, traverse: str) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "vprdb",
            "ingest",
            target,
            source,
            "--traverse",
            traverse,
            "--frame-positions",
            "--batch-size",
            "2",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def run_together(target: str, traverses: dict[str, str], teams: list[str]) -> None:
    procs = [ingest_process(target, traverses[t], t) for t in teams]
    outcomes = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
    for team, (code, stderr) in zip(teams, outcomes, strict=True):
        assert code == 0, f"{team}: exit {code}\n{stderr}"


@pytest.mark.parametrize("writers", [2, 4])
def test_concurrent_ingests_into_one_postgresql_map_lose_no_utility_update(
    writers, traverses, base_map, pg_database
):
    copy_map(base_map, pg_database)
    teams = TEAMS[:writers]
    run_together(pg_database, traverses, teams)

    assert traverse_counts(pg_database) == {"first": FRAMES, **dict.fromkeys(teams, FRAMES)}
    assert map_problems(pg_database) == []
    check = run_cli("utility", pg_database, "--recompute", "--check", "--json", check=False)
    assert check.returncode == 0, check.stderr
    assert recompute_gap(pg_database) < 1e-9
    order = place_traverse_order(pg_database)
    switches = int(np.count_nonzero(np.diff(order[FRAMES:])))
    print(f"{writers} writers: the traverse changes {switches} times along the commit order")


def test_four_postgresql_writers_under_the_sampled_estimator_leave_a_map_that_checks_and_is_coded(
    traverses, base_map, pg_database, tmp_path
):
    """A fleet on the bounded-cost path: the sampled estimator and a stored global index. Each writer
    estimates its places and codes them in its own transactions; the replay in commit order must give
    the stored sums, and every place must have its code."""
    sampled = str(tmp_path / "sampled.vprdb")
    copy_map(base_map, sampled)
    run_cli("utility", sampled, "--estimator", "sampled", "--samples", "4")
    run_cli("index", sampled)
    copy_map(sampled, pg_database)
    run_together(pg_database, traverses, TEAMS)

    assert traverse_counts(pg_database) == {"first": FRAMES, **dict.fromkeys(TEAMS, FRAMES)}
    assert map_problems(pg_database) == []
    check = run_cli("utility", pg_database, "--check", check=False)
    assert check.returncode == 0, check.stderr
    with MapStore.open(pg_database, readonly=True) as store:
        assert store.utility_engine() == "sampled"
        assert store.index_status() == (FRAMES, 5 * FRAMES, 5 * FRAMES)


HOLD_WRITER = """
import sys, time
from vprdb.store import MapStore
with MapStore.open(sys.argv[1]).writer() as w:
    w.ensure_traverse("held")
    print("holding", flush=True)
    time.sleep(120)
"""


def test_a_second_duckdb_writer_gets_a_one_line_busy_error_and_the_file_stays_whole(
    base_map, tmp_path, traverses
):
    path = str(tmp_path / "city.vprdb")
    Path(path).write_bytes(Path(base_map).read_bytes())
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_WRITER, path], stdout=subprocess.PIPE, text=True, cwd=REPO
    )
    try:
        assert holder.stdout.readline().strip() == "holding"
        proc = run_cli(
            "ingest", path, traverses["team1"], "--traverse", "team1", "--frame-positions", check=False
        )
        assert proc.returncode == 1
        assert proc.stderr.strip().splitlines() == [f"error: map {path} is in use by another writer"]
    finally:
        holder.kill()
        holder.wait()
    assert map_problems(path) == []  # the killed holder's transaction left nothing behind
    assert traverse_counts(path) == {"first": FRAMES}
    assert recompute_gap(path) < 1e-9
