"""SIGKILL `vprdb ingest` at many seeded random moments; after every kill the map must be whole.

    python -m benchmarks.bench_faults [--kills 30] [--frames 12] [--seed 0] [--backend duckdb|postgresql]
                                      [--quick] [--out FILE.json]

A round starts from an empty map and re-runs the same ingest, killing each run a seeded random delay after
its first write, until a run completes by itself; then a new round starts. After every kill: the map opens,
holds only whole places (tests/mapcheck.py), its utility equals a batch recompute over the places present,
and it holds no fewer places than before. Prints how many kill points were tried, how many landed mid-run
(some places of the traverse stored, not all), and every violation (there should be none).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from mapcheck import create_small_map, map_problems, recompute_gap, traverse_counts, write_traverses  # noqa: E402
from pgserver import PgServer  # noqa: E402

from vprdb.store import MapStore  # noqa: E402


def start(target: str, source: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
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
        stderr=subprocess.DEVNULL,
        cwd=REPO,
        env=env,
    )


def progress(target: str) -> tuple[bool, int]:
    with MapStore.open(target, readonly=True) as store:
        return store.vocabulary() is not None, store.place_count()


def first_write(target: str):
    """A cheap probe that turns true once this run has written to the map."""
    if "://" in target:  # PostgreSQL readers never block the writer: watch for its first commit
        now = progress(target)
        return lambda: progress(target) != now
    path = Path(target)
    wal, mtime = path.with_name(path.name + ".wal"), path.stat().st_mtime_ns
    return lambda: wal.exists() or path.stat().st_mtime_ns != mtime


def kill_once(target: str, source: str, delay_s: float) -> bool:
    proc = start(target, source)
    written = first_write(target)
    while proc.poll() is None and not written():
        time.sleep(0.01)
    deadline = time.monotonic() + delay_s
    while proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    if proc.poll() is not None:
        return False
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return True


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kills", type=int, default=30, help="kill points to try")
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-delay", type=float, default=2.0, help="seconds after the first write, at most")
    p.add_argument("--backend", choices=("duckdb", "postgresql"), default="duckdb")
    p.add_argument("--quick", action="store_true", help="6 kill points")
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    kills = 6 if args.quick else args.kills
    rng = random.Random(args.seed)
    server = PgServer().start() if args.backend == "postgresql" else None
    tried = mid_run = completed_rounds = 0
    violations: list[str] = []
    started = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            route = write_traverses(Path(tmp), ["day"], frames=args.frames)["day"]
            fresh = (
                server.create_database
                if server
                else lambda: str(Path(tmp) / f"round{completed_rounds}.vprdb")
            )
            target, before = create_small_map(fresh()), 0
            while tried < kills:
                delay = rng.uniform(0.0, args.max_delay)
                killed = kill_once(target, route, delay)
                problems = map_problems(target)
                gap = recompute_gap(target)
                stored = traverse_counts(target).get("day", 0)
                tag = f"kill point {tried + 1} (+{delay:.2f} s)" if killed else "completed run"
                if problems or gap > 1e-9 or stored < before:
                    violations.append(f"{tag}: {problems}, gap {gap:.1e}, {before} -> {stored} places")
                if killed:
                    tried += 1
                    mid_run += 0 < stored < args.frames
                    before = stored
                    print(f"{tag}: {stored}/{args.frames} places, whole: {not problems}, gap {gap:.1e}")
                    continue
                if stored != args.frames:
                    violations.append(f"a run ended by itself with {stored}/{args.frames} places")
                completed_rounds += 1
                target, before = create_small_map(fresh()), 0
    finally:
        if server:
            server.remove()
    result = {
        "benchmark": "faults",
        "backend": args.backend,
        "seed": args.seed,
        "frames": args.frames,
        "kill_points_tried": tried,
        "kills_mid_run": mid_run,
        "rounds_completed": completed_rounds,
        "violations": violations,
        "seconds": round(time.perf_counter() - started, 1),
        "load_avg": [round(v, 2) for v in os.getloadavg()],
    }
    print(
        f"{args.backend}: {tried} kill points tried ({mid_run} mid-run), {completed_rounds} rounds "
        f"re-run to completion, {len(violations)} violations"
    )
    for v in violations:
        print("  VIOLATION", v)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    sys.exit(1 if violations else 0)


if __name__ == "__main__":
    main()
