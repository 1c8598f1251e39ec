"""Ingest rate with 1, 2 and 4 concurrent `vprdb ingest` processes writing into one PostgreSQL map.

    python -m benchmarks.bench_concurrency [--frames 12] [--writers 1,2,4] [--full] [--threads 1] [--out F]

Each writer ingests its own traverse of one synthetic street (batch size 2, so their transactions
interleave) into a copy of one base map whose vocabulary was fitted beforehand. Reported per run: the wall
time from launch to the last exit (model loading included), the aggregate rate over that wall time, each
writer's own rate (its ingest phase only, as it reports it), how often the commit order switches between
traverses (0 would mean the writers never overlapped), and the check that the stored utility equals a batch
recompute. A private PostgreSQL server is started from /usr/lib/postgresql/15/bin for the run.
Default settings are the test maps' (320x240, 128 keypoints); --full uses the map defaults (640x480, 2048).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from mapcheck import (  # noqa: E402
    SMALL,
    map_problems,
    place_traverse_order,
    recompute_gap,
    traverse_counts,
    write_traverses,
)
from pgserver import PgServer  # noqa: E402

from vprdb.config import map_settings  # noqa: E402
from vprdb.store import MapStore  # noqa: E402
from vprdb.store.transfer import copy_map  # noqa: E402

REPORT = re.compile(r"ingested (\d+), skipped \d+, duplicates \d+ in ([\d.]+) s")


def ingest(target: str, source: str, traverse: str, threads: int) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": str(threads), "COLUMNS": "200"}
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
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env=env,
    )


def run_writers(base: str, url: str, traverses: dict[str, str], teams: list[str], threads: int) -> dict:
    copy_map(base, url)
    start = time.perf_counter()
    procs = [ingest(url, traverses[t], t, threads) for t in teams]
    errs = [p.communicate()[1] for p in procs]
    wall = time.perf_counter() - start
    own = []
    for team, p, err in zip(teams, procs, errs, strict=True):
        if p.returncode != 0:
            raise SystemExit(f"{team}: exit {p.returncode}\n{err}")
        found = REPORT.search(err)
        own.append(int(found[1]) / float(found[2]))
    counts = traverse_counts(url)
    frames = sum(counts[t] for t in teams)
    order = place_traverse_order(url)[counts["first"] :]
    return {
        "writers": len(teams),
        "frames": frames,
        "wall_s": round(wall, 2),
        "aggregate_img_per_s": round(frames / wall, 3),
        "writer_img_per_s": [round(r, 3) for r in own],
        "commit_order_switches": int(np.count_nonzero(np.diff(order))),
        "recompute_gap": recompute_gap(url),
        "problems": map_problems(url),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=12, help="frames per traverse")
    p.add_argument("--writers", default="1,2,4")
    p.add_argument("--full", action="store_true", help="the map defaults (640x480, 2048 keypoints)")
    p.add_argument("--quick", action="store_true", help="6 frames per traverse")
    p.add_argument("--threads", type=int, default=1, help="torch threads per writer (OMP_NUM_THREADS)")
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    frames = 6 if args.quick else args.frames
    writers = [int(w) for w in args.writers.split(",")]
    settings = map_settings(position_kind="frames") if args.full else SMALL
    server = PgServer().start()
    runs = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            names = ["first", *(f"team{i}" for i in range(1, max(writers) + 1))]
            traverses = write_traverses(Path(tmp), names, frames=frames)
            base = str(Path(tmp) / "base.vprdb")
            MapStore.create(base, settings).close()
            first = ingest(base, traverses["first"], "first", args.threads)
            if first.wait() != 0:
                raise SystemExit(first.stderr.read())
            for n in writers:
                url = server.create_database()
                runs.append(run_writers(base, url, traverses, names[1 : n + 1], args.threads))
                r = runs[-1]
                print(
                    f"{n} writer(s): {r['frames']} frames in {r['wall_s']:.1f} s wall "
                    f"({r['aggregate_img_per_s']:.2f} img/s aggregate, per writer "
                    f"{', '.join(f'{v:.2f}' for v in r['writer_img_per_s'])} img/s), "
                    f"{r['commit_order_switches']} traverse switches in commit order, "
                    f"recompute gap {r['recompute_gap']:.1e}, problems {r['problems'] or 'none'}"
                )
    finally:
        server.remove()
    result = {
        "benchmark": "concurrency",
        "backend": "postgresql-15",
        "frames_per_traverse": frames,
        "threads_per_writer": args.threads,
        "settings": {
            "width": settings.width,
            "height": settings.height,
            "max_keypoints": settings.max_keypoints,
        },
        "load_avg": [round(v, 2) for v in os.getloadavg()],
        "cores": os.cpu_count(),
        "runs": runs,
    }
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
