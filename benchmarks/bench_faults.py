"""SIGKILL vprdb at seeded random moments of every command that writes; after every kill the maps are whole.

    python -m benchmarks.bench_faults [--kills 16] [--frames 8] [--seed 0] [--quick] [--out FILE.json]
                                      [--scenarios ingest,create,create-ingest,compact,copy,upgrade,pg]

Scenarios, each `--kills` kill points (`--quick`: 3), every kill one seeded random moment:
- ingest: rounds of one ingest re-run and killed a random delay after its first write, until a run
  completes by itself. After each kill the map holds no fewer places than before, all of them whole.
- create: `vprdb init NEW`, killed while the new map is being built (its hidden file exists) or just
  before or after. NEW is then absent or a whole empty map; a re-run makes it.
- create-ingest: `vprdb ingest NEW ...` that creates the map it fills, killed at any moment.
- compact: `vprdb compact COPY --batch-size 1` on a copy of a filled map. Every place is then whole,
  either untouched or compacted as an uninterrupted run compacts it; the utility is unchanged; a
  re-run completes it to exactly what an uninterrupted run leaves.
- copy: `vprdb copy SRC DST`. DST is then absent or holds every place of SRC; SRC is unchanged.
- upgrade: `vprdb db upgrade` of a map taken down to the base revision (one revision exists, so the
  upgrade builds every table). The schema is then all there or none of it; never a part.
- pg: two ingests of two traverses into one PostgreSQL map at once, one of them killed a random delay
  after its first commit; the other completes. Needs the PostgreSQL 15 binaries (tests/pgserver.py) or
  VPRDB_TEST_PG_URL; skipped without them.
After every kill: each map opens and holds only whole places (tests/mapcheck.py), its utility equals a
batch recompute, and every place committed before the kill is still there with the same bytes. Prints
the kill points per scenario, how many landed while the command was writing, and every violation
(lost or half places, or anything else; there should be none).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

import sqlalchemy as sa  # noqa: E402
from fuzzing import snapshot  # noqa: E402
from mapcheck import (  # noqa: E402
    create_small_map,
    map_problems,
    recompute_gap,
    traverse_counts,
    write_traverses,
)

from vprdb.store import MapStore, downgrade_map  # noqa: E402
from vprdb.store.schema import MAP_TABLES  # noqa: E402

SCENARIOS = ("ingest", "create", "create-ingest", "compact", "copy", "upgrade", "pg")


@dataclass
class Tally:
    kill_points: int = 0
    inside: int = 0  # kills that landed while the command was writing (after its first write, before its end)
    lost_places: int = 0
    half_places: int = 0
    violations: list[str] = field(default_factory=list)


def vprdb(*args: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "vprdb", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=REPO,
        env=env,
    )


def finish(*args: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "vprdb", *args], capture_output=True, text=True, cwd=REPO, env=os.environ
    )
    if proc.returncode != 0:
        raise RuntimeError(f"vprdb {' '.join(args)} failed: {proc.stderr.strip()[-500:]}")


def kill_when(proc: subprocess.Popen, ready: Callable[[], bool], delay_s: float) -> bool:
    """SIGKILL `delay_s` after `ready()` first holds; False when the run ended by itself first."""
    while proc.poll() is None and not ready():
        time.sleep(0.005)
    deadline = time.monotonic() + delay_s
    while proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    if proc.poll() is not None:
        return False
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return True


def written(target: str) -> Callable[[], bool]:
    """Turns true once a process has written to the map (DuckDB: its WAL or mtime; PostgreSQL: a commit)."""
    if "://" in target:
        now = counts(target)
        return lambda: counts(target) != now
    path = Path(target)
    wal, mtime = path.with_name(path.name + ".wal"), path.stat().st_mtime_ns
    return lambda: wal.exists() or path.stat().st_mtime_ns != mtime


def counts(target: str) -> tuple[bool, int]:
    with MapStore.open(target, readonly=True) as store:
        return store.vocabulary() is not None, store.place_count()


def being_made(path: Path) -> Callable[[], bool]:
    """True while the hidden file a new DuckDB map is built in exists."""
    return lambda: any(path.parent.glob(f".{path.name}.*.creating"))


def whole(target: str, before: dict, tally: Tally, tag: str) -> dict:
    """Check a map after a kill; returns its places now."""
    problems = map_problems(target)
    gap = recompute_gap(target)
    now = snapshot(target) if "://" not in target else pg_snapshot(target)
    lost = [p for p in before if p not in now]
    changed = [p for p in before if p in now and now[p] != before[p]]
    half = [p for p in problems if "places" in p or "cluster rows" in p]
    tally.lost_places += len(lost) + len(changed)
    tally.half_places += sum(int(p.split()[0]) for p in half if p.split()[0].isdigit())
    if problems or not gap < 1e-9 or lost or changed:
        tally.violations.append(f"{tag}: {problems}, gap {gap:.1e}, {len(lost)} lost, {len(changed)} changed")
    return now


def pg_snapshot(url: str) -> dict:
    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as conn:
            rows = conn.execute(
                sa.text(
                    "SELECT p.id, t.name, p.sha256, md5(p.image), md5(p.vlad) FROM places p "
                    "JOIN traverses t ON t.id = p.traverse_id"
                )
            ).all()
    finally:
        engine.dispose()
    return {r[0]: tuple(r[1:]) for r in rows}


# ------------------------------------------------------------------------------------------ scenarios


def ingest_args(target: str, route: str, traverse: str = "day") -> list[str]:
    return ["ingest", target, route, "--traverse", traverse, "--frame-positions", "--batch-size", "2"]


def scenario_ingest(env: Env, kills: int, tally: Tally) -> None:
    rounds = 0
    target, before = create_small_map(env.fresh()), {}
    while tally.kill_points < kills:
        delay = env.rng.uniform(0.0, 3.0)
        killed = kill_when(vprdb(*ingest_args(target, env.route)), written(target), delay)
        tag = f"ingest kill {tally.kill_points + 1} (+{delay:.2f} s)"
        now = whole(target, before, tally, tag)
        stored = traverse_counts(target).get("day", 0)
        if killed:
            tally.kill_points += 1
            tally.inside += 1
            before = now
            continue
        if stored != env.frames:
            tally.violations.append(f"a run ended by itself with {stored}/{env.frames} places")
        rounds += 1
        target, before = create_small_map(env.fresh()), {}


def scenario_create(env: Env, kills: int, tally: Tally) -> None:
    for k in range(kills):
        path = Path(env.fresh())
        delay = env.rng.uniform(0.0, 0.2)
        killed = kill_when(vprdb("init", str(path)), being_made(path), delay)
        tally.kill_points += 1
        tally.inside += killed
        tag = f"create kill {k + 1} (+{delay:.2f} s)"
        if path.exists():
            whole(str(path), {}, tally, tag)
        else:
            finish("init", str(path))  # nothing in the way of the re-run
            whole(str(path), {}, tally, tag + ", re-run")
        stray = [p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}.")]
        if stray and not killed:
            tally.violations.append(f"{tag}: a hidden file left by a run that was not killed: {stray}")


def scenario_create_ingest(env: Env, kills: int, tally: Tally) -> None:
    for k in range(kills):
        path = Path(env.fresh())
        delay = env.rng.uniform(0.0, 6.0)
        proc = vprdb(*ingest_args(str(path), env.route))
        time.sleep(delay)
        killed = proc.poll() is None
        if killed:
            proc.send_signal(signal.SIGKILL)
        proc.wait()
        tally.kill_points += 1
        tag = f"create-ingest kill {k + 1} (+{delay:.2f} s)"
        tally.inside += killed and (path.exists() or being_made(path)())
        before = whole(str(path), {}, tally, tag) if path.exists() else {}
        finish(*ingest_args(str(path), env.route))  # the re-run completes it
        whole(str(path), before, tally, tag + ", re-run")
        if traverse_counts(str(path)) != {"day": env.frames}:
            tally.violations.append(f"{tag}: the re-run left {traverse_counts(str(path))}")


def keypoint_counts(target: str):
    with MapStore.open(target, readonly=True) as store:
        return store.keypoint_counts()


def scenario_compact(env: Env, kills: int, tally: Tally) -> None:
    filled = env.filled_map()
    reference = env.fresh()
    shutil.copy(filled, reference)
    finish("compact", reference, "--batch-size", "1")
    ids, original = keypoint_counts(filled)
    _, compacted = keypoint_counts(reference)
    for k in range(kills):
        target = env.fresh()
        shutil.copy(filled, target)
        before = snapshot(target)
        delay = env.rng.uniform(0.0, 1.5)
        killed = kill_when(vprdb("compact", target, "--batch-size", "1"), written(target), delay)
        tally.kill_points += 1
        tag = f"compact kill {k + 1} (+{delay:.2f} s)"
        whole(target, before, tally, tag)
        ids_now, now = keypoint_counts(target)
        untouched = (now == original).all(axis=1)
        done = (now == compacted).all(axis=1)
        if not (ids_now == ids).all() or not (untouched | done).all():
            tally.half_places += int((~(untouched | done)).sum())
            tally.violations.append(f"{tag}: {int((~(untouched | done)).sum())} places half compacted")
        tally.inside += killed
        finish("compact", target, "--batch-size", "1")
        if not (keypoint_counts(target)[1] == compacted).all():
            tally.violations.append(f"{tag}: the re-run did not compact as an uninterrupted run does")


def scenario_copy(env: Env, kills: int, tally: Tally) -> None:
    src = env.filled_map()
    source_places = snapshot(src)
    digest = Path(src).read_bytes()
    for k in range(kills):
        dst = Path(env.fresh())
        delay = env.rng.uniform(0.0, 0.3)
        killed = kill_when(vprdb("copy", src, str(dst)), being_made(dst), delay)
        tally.kill_points += 1
        tally.inside += killed
        tag = f"copy kill {k + 1} (+{delay:.2f} s)"
        if dst.exists():
            copied = whole(str(dst), {}, tally, tag)
            if copied != source_places:
                tally.lost_places += len(set(source_places) - set(copied))
                tally.violations.append(f"{tag}: the copy holds {len(copied)} of {len(source_places)} places")
        if Path(src).read_bytes() != digest:
            tally.violations.append(f"{tag}: the source changed")


def schema_tables(path: str) -> set[str]:
    engine = sa.create_engine(f"duckdb:///{path}", poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as conn:
            return set(sa.inspect(conn).get_table_names())
    finally:
        engine.dispose()


def scenario_upgrade(env: Env, kills: int, tally: Tally) -> None:
    base = env.fresh()
    create_small_map(base)
    downgrade_map(base)
    for k in range(kills):
        target = env.fresh()
        shutil.copy(base, target)
        delay = env.rng.uniform(0.0, 0.3)
        killed = kill_when(vprdb("db", "upgrade", target), written(target), delay)
        tally.kill_points += 1
        tables = schema_tables(target) - {"alembic_version"}
        tag = f"upgrade kill {k + 1} (+{delay:.2f} s)"
        if tables and tables != set(MAP_TABLES):
            tally.violations.append(f"{tag}: a part of the schema: {sorted(tables)}")
        tally.inside += killed


def scenario_pg(env: Env, kills: int, tally: Tally) -> None:
    if env.pg is None:
        print("pg: no PostgreSQL server (no binaries, no VPRDB_TEST_PG_URL): skipped")
        return
    for k in range(kills):
        url = create_small_map(env.pg())
        before = {}
        victim = env.rng.choice(["day", "night"])
        procs = {name: vprdb(*ingest_args(url, env.routes[name], name)) for name in ("day", "night")}
        delay = env.rng.uniform(0.0, 3.0)
        killed = kill_when(procs[victim], written(url), delay)
        survivor = procs["night" if victim == "day" else "day"]
        survivor.wait(timeout=600)
        tally.kill_points += 1
        tag = f"pg kill {k + 1} ({victim} +{delay:.2f} s)"
        if survivor.returncode != 0:
            tally.violations.append(f"{tag}: the other writer failed ({survivor.returncode})")
        before = whole(url, before, tally, tag)
        tally.inside += killed
        finish(*ingest_args(url, env.routes[victim], victim))
        whole(url, before, tally, tag + ", re-run")
        if traverse_counts(url) != {"day": env.frames, "night": env.frames}:
            tally.violations.append(f"{tag}: after the re-run {traverse_counts(url)}")


RUNS = {
    "ingest": scenario_ingest,
    "create": scenario_create,
    "create-ingest": scenario_create_ingest,
    "compact": scenario_compact,
    "copy": scenario_copy,
    "upgrade": scenario_upgrade,
    "pg": scenario_pg,
}


class Env:
    """Seeded randomness, a folder of fresh map paths, the route's frames, a PostgreSQL server if any."""

    def __init__(self, root: Path, frames: int, seed: int, pg) -> None:
        self.root = root
        self.frames = frames
        self.rng = random.Random(seed)
        self.routes = write_traverses(root, ["day", "night"], frames=frames)
        self.route = self.routes["day"]
        self.pg = pg
        self._n = 0
        self._filled: str | None = None

    def fresh(self) -> str:
        self._n += 1
        folder = self.root / f"run{self._n}"
        folder.mkdir()
        return str(folder / "map.vprdb")

    def filled_map(self) -> str:
        if self._filled is None:
            self._filled = create_small_map(self.fresh())
            finish(*ingest_args(self._filled, self.route))
        return self._filled


def postgres():
    """(a callable giving fresh database URLs, a cleanup) or (None, None) without a server."""
    admin = os.environ.get("VPRDB_TEST_PG_URL")
    if admin:
        from pgserver import create_database

        return (lambda: create_database(admin)), (lambda: None)
    from pgserver import PgServer, have_binaries

    if not have_binaries():
        return None, None
    server = PgServer().start()
    return server.create_database, server.remove


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kills", type=int, default=16, help="kill points per scenario")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenarios", default=",".join(SCENARIOS))
    p.add_argument("--quick", action="store_true", help="3 kill points per scenario")
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    kills = 3 if args.quick else args.kills
    chosen = [s for s in args.scenarios.split(",") if s]
    unknown = sorted(set(chosen) - set(SCENARIOS))
    if unknown:
        p.error(f"unknown scenarios: {', '.join(unknown)}")
    pg, cleanup = postgres() if "pg" in chosen else (None, None)
    tallies: dict[str, Tally] = {}
    started = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            env = Env(Path(tmp), args.frames, args.seed, pg)
            for name in chosen:
                tally = tallies[name] = Tally()
                t0 = time.perf_counter()
                RUNS[name](env, kills, tally)
                print(
                    f"{name:14s} {tally.kill_points:4d} kill points, {tally.inside:3d} inside the write, "
                    f"{tally.lost_places} lost, {tally.half_places} half places, "
                    f"{len(tally.violations)} violations ({time.perf_counter() - t0:.0f} s)",
                    flush=True,
                )
    finally:
        if cleanup:
            cleanup()
    total = sum(t.kill_points for t in tallies.values())
    violations = [v for t in tallies.values() for v in t.violations]
    lost = sum(t.lost_places for t in tallies.values())
    half = sum(t.half_places for t in tallies.values())
    print(f"{total} kill points: {lost} lost places, {half} half places, {len(violations)} violations")
    for v in violations:
        print("  VIOLATION", v)
    result = {
        "benchmark": "faults",
        "seed": args.seed,
        "frames": args.frames,
        "kill_points": total,
        "scenarios": {
            name: {
                "kill_points": t.kill_points,
                "inside": t.inside,
                "lost_places": t.lost_places,
                "half_places": t.half_places,
                "violations": t.violations,
            }
            for name, t in tallies.items()
        },
        "lost_places": lost,
        "half_places": half,
        "seconds": round(time.perf_counter() - started, 1),
        "load_avg": [round(v, 2) for v in os.getloadavg()],
    }
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    sys.exit(1 if violations else 0)


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # a stopped run still removes its server
    main()
