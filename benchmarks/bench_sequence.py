"""Milliseconds per place-filter update at 1k, 10k and 100k places, C = 20.

Run: `python -m benchmarks.bench_sequence [--out FILE.json]`.

The map is split into traverses of 500 places, shuffled, so the filter sorts its own chains as in a real map.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from vprdb.config import SequenceSettings
from vprdb.sequence import PlaceFilter


def time_updates(num_places: int, top_c: int, frames: int, seed: int = 0) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    perm = rng.permutation(num_places)
    traverse_ids, seq_index = perm // 500, perm % 500
    filt = PlaceFilter(traverse_ids, seq_index, SequenceSettings())
    shortlists = [rng.choice(num_places, top_c, replace=False) for _ in range(frames)]
    scores = rng.uniform(0.0, 0.05, (frames, top_c))
    for places, s in zip(shortlists[:5], scores[:5], strict=True):  # warm-up
        filt.update(places, s)
    times = []
    for places, s in zip(shortlists, scores, strict=True):
        start = time.perf_counter()
        filt.update(places, s)
        times.append(time.perf_counter() - start)
    ms = 1e3 * np.array(times)
    return {
        "places": num_places,
        "top_c": top_c,
        "frames": frames,
        "median_ms": float(np.median(ms)),
        "p90_ms": float(np.percentile(ms, 90)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000, 10_000, 100_000])
    parser.add_argument("--top-c", type=int, default=20)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = parser.parse_args()
    rows = [time_updates(n, args.top_c, args.frames) for n in args.sizes]
    print(f"{'places':>8} {'C':>3} {'median ms':>10} {'p90 ms':>8}")
    for r in rows:
        print(f"{r['places']:>8} {r['top_c']:>3} {r['median_ms']:>10.3f} {r['p90_ms']:>8.3f}")
    if args.out:
        machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
        report = {"benchmark": "sequence", "machine": machine, "rows": rows}
        args.out.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
