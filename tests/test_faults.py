"""Crashes and outages during ingest: what was committed is whole, and a re-run completes the traverse.

Every batch is one transaction, so a SIGKILL at any moment leaves whole places whose utility sums equal a
batch recompute over exactly those places; a stopped PostgreSQL server ends the run with a one-line error.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import sqlalchemy as sa
from conftest import REPO, run_cli
from mapcheck import create_small_map, map_problems, recompute_gap, traverse_counts, write_traverses

pytest_plugins = ["pgserver"]
FRAMES = 10

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def route(tmp_path_factory) -> str:
    return write_traverses(tmp_path_factory.mktemp("route"), ["day"], frames=FRAMES)["day"]


def start_ingest(target: str, source: str) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "vprdb",
            "ingest",
            target,
            source,
            "--traverse",
            "day",
            "--frame-positions",
            "--batch-size",
            "2",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def duckdb_written(path: Path) -> callable:
    """True once the writer has touched the file (its WAL exists, or the file changed)."""
    wal = path.with_name(path.name + ".wal")
    first = path.stat().st_mtime_ns
    return lambda: wal.exists() or path.stat().st_mtime_ns != first


def kill_after_first_write(proc: subprocess.Popen, written, delay_s: float) -> bool:
    """SIGKILL `delay_s` after the first write; False when the run ended by itself first."""
    while proc.poll() is None and not written():
        time.sleep(0.01)
    deadline = time.monotonic() + delay_s
    while proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    if proc.poll() is not None:
        return False
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return True


def test_an_ingest_killed_at_random_moments_leaves_whole_places_and_a_rerun_completes_it(route, tmp_path):
    path = tmp_path / "city.vprdb"
    create_small_map(str(path))
    rng = random.Random(7)
    counts = []
    for _ in range(3):
        proc = start_ingest(str(path), route)
        killed = kill_after_first_write(proc, duckdb_written(path), rng.uniform(0.0, 1.2))
        assert killed or proc.returncode == 0, proc.stderr.read()
        assert map_problems(str(path)) == []
        assert recompute_gap(str(path)) < 1e-9
        counts.append(traverse_counts(str(path)).get("day", 0))
        if not killed:
            break
    print(f"places after each kill: {counts} of {FRAMES}")
    assert counts == sorted(counts)  # a re-run never loses what an earlier run committed
    final = run_cli("ingest", str(path), route, "--traverse", "day", "--frame-positions", "--batch-size", "2")
    assert f"ingested {FRAMES - counts[-1]}, skipped 0, duplicates {counts[-1]}" in final.stderr
    assert traverse_counts(str(path)) == {"day": FRAMES}
    assert map_problems(str(path)) == []
    assert recompute_gap(str(path)) < 1e-9


def place_count(url: str) -> int:
    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as conn:
            return conn.execute(sa.text("SELECT count(*) FROM places")).scalar_one()
    finally:
        engine.dispose()


def test_a_postgresql_server_stopped_mid_ingest_gives_a_one_line_error_and_a_rerun_resumes(route, private_pg):
    server = private_pg
    url = create_small_map(server.create_database())
    proc = start_ingest(url, route)
    while proc.poll() is None and place_count(url) == 0:
        time.sleep(0.05)
    assert proc.poll() is None, "the ingest ended before the server could be stopped"
    server.stop("fast")
    assert proc.wait(timeout=120) == 1
    lines = proc.stderr.read().strip().splitlines()
    assert "Traceback" not in "\n".join(lines)
    assert lines[-1].startswith("error: ") and url in lines[-1] and "connect" in lines[-1]

    server.start()
    stored = place_count(url)
    assert 0 < stored < FRAMES and map_problems(url) == [] and recompute_gap(url) < 1e-9
    final = run_cli("ingest", url, route, "--traverse", "day", "--frame-positions", "--batch-size", "2")
    assert f"ingested {FRAMES - stored}, skipped 0, duplicates {stored}" in final.stderr
    assert traverse_counts(url) == {"day": FRAMES}
    assert map_problems(url) == [] and recompute_gap(url) < 1e-9


def test_a_connection_cut_inside_a_write_is_a_one_line_error_and_rolls_back(pg_database):
    from vprdb.errors import VprdbError
    from vprdb.store import MapStore

    create_small_map(pg_database)
    store = MapStore.open(pg_database)
    admin = sa.create_engine(pg_database, poolclass=sa.pool.NullPool)
    with pytest.raises(VprdbError) as err, store.writer() as w:
        w.ensure_traverse("day")
        with admin.connect() as conn:  # what a server shutdown or a network cut does to the writer
            conn.execute(
                sa.text(
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                    "WHERE datname = current_database() AND pid <> pg_backend_pid()"
                )
            )
        w.ensure_traverse("night")
    admin.dispose()
    message = str(err.value)
    assert message.startswith(f"map {pg_database}: the database connection failed (") and "\n" not in message
    assert traverse_counts(pg_database) == {}  # the open transaction was rolled back
    store.close()


def test_a_connection_cut_inside_a_staged_update_is_the_connection_error(pg_database):
    """The cut lands between staging the deltas and applying them: the error is the cut's, not that of
    cleaning up after it on the dead connection."""
    import numpy as np

    from vprdb.errors import VprdbError
    from vprdb.store.engine import database_errors
    from vprdb.store.schema import place_clusters
    from vprdb.store.writer import apply_deltas

    create_small_map(pg_database)
    engine = sa.create_engine(pg_database, poolclass=sa.pool.NullPool)
    admin = sa.create_engine(pg_database, poolclass=sa.pool.NullPool)

    def cut_before_the_staged_rows(conn, cursor, statement, *_):
        if statement.startswith("INSERT INTO vprdb_stage_"):
            with admin.connect() as other:
                other.execute(sa.text("SELECT pg_terminate_backend(:pid)"), {"pid": conn.info["pid"]})

    sa.event.listen(engine, "before_cursor_execute", cut_before_the_staged_rows)
    stage = {"place_id": np.array([1]), "cluster": np.array([0]), "delta": np.array([0.5])}
    writing = database_errors(pg_database)
    with pytest.raises(VprdbError) as err, writing, engine.connect() as conn, conn.begin():
        conn.info["pid"] = conn.execute(sa.text("SELECT pg_backend_pid()")).scalar()
        apply_deltas(conn, place_clusters, "ps_sum", stage)
    engine.dispose()
    admin.dispose()
    assert str(err.value).startswith(f"map {pg_database}: the database connection failed (")
