"""Incremental utility update per new place vs. a batch recompute, on synthetic VLAD slices.

    python -m benchmarks.bench_utility [--out FILE.json] [--sizes 1000,10000,100000] [--batch 1000,10000]

Wall and process CPU time are both given: on a shared machine the CPU time is the steadier figure.
Per-insert time is the median of several insertions into a map that already holds N places (the sums of a
resumed map are given, so building a 100k map needs no O(N^2) recompute); the batch time is one
`batch_utility` call over N places. Targets: <= 100 ms per insert at 100k, >= 1000x faster than
the batch at 10k.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from vprdb.utility import IncrementalUtility, batch_utility

default_conf = {"num_clusters": 16, "dim": 112, "radius": 2.0, "seed": 0}


def synthetic_map(n: int, conf: dict, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Official slices (intra- then L2-normalised residuals), ~1% absent clusters, one place per frame."""
    k, d = conf["num_clusters"], conf["dim"]
    slices = rng.standard_normal((n, k, d), dtype=np.float32)
    slices /= np.linalg.norm(slices, axis=-1, keepdims=True)
    slices /= np.sqrt(k)
    presence = rng.random((n, k)) > 0.01
    positions = np.stack([np.arange(n, dtype=np.float64), np.zeros(n)], 1)
    return slices, presence, positions


def time_inserts(n: int, repeats: int, conf: dict) -> dict:
    rng = np.random.default_rng(conf["seed"])
    k = conf["num_clusters"]
    slices, presence, positions = synthetic_map(n + repeats, conf, rng)
    inc = IncrementalUtility(
        k,
        conf["radius"],
        slices[:n],
        presence[:n],
        positions[:n],
        ps_sum=np.zeros((n, k)),
        neg_count=np.zeros(n, np.int64),
        es_sum=np.zeros(k),
    )
    wall, cpu = [], []
    for i in range(n, n + repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        inc.add(slices[i], presence[i], positions[i])
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return {
        "n": n,
        "median_ms": 1e3 * float(np.median(wall)),
        "max_ms": 1e3 * float(np.max(wall)),
        "median_cpu_ms": 1e3 * float(np.median(cpu)),
        "repeats": repeats,
    }


def time_batch(n: int, conf: dict) -> dict:
    slices, presence, positions = synthetic_map(n, conf, np.random.default_rng(conf["seed"]))
    start, start_cpu = time.perf_counter(), time.process_time()
    batch_utility(slices, presence, positions, conf["radius"])
    return {"n": n, "seconds": time.perf_counter() - start, "cpu_seconds": time.process_time() - start_cpu}


def main(sizes: list[int], batch_sizes: list[int], conf: dict | None = None) -> dict:
    conf = {**default_conf, **(conf or {})}
    inserts = [time_inserts(n, max(5, min(50, 200_000 // n)), conf) for n in sizes]
    batches = [time_batch(n, conf) for n in batch_sizes]
    by_n = {r["n"]: r["median_ms"] for r in inserts}
    ratios = {b["n"]: 1e3 * b["seconds"] / by_n[b["n"]] for b in batches if b["n"] in by_n}
    return {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "conf": conf,
        "insert": inserts,
        "batch": batches,
        "batch_over_insert": ratios,
        "targets": {"insert_ms_at_100k": 100.0, "batch_over_insert_at_10k": 1000.0},
    }


def print_table(result: dict) -> None:
    conf = result["conf"]
    print(f"utility update, K={conf['num_clusters']} D={conf['dim']}, {result['machine']}")
    print(
        f"{'N':>8} {'insert median ms':>17} {'(cpu ms)':>9} {'insert max ms':>14} {'batch s':>9} "
        f"{'batch/insert':>13}"
    )
    batch = {b["n"]: b["seconds"] for b in result["batch"]}
    for r in result["insert"]:
        n = r["n"]
        b = f"{batch[n]:9.2f}" if n in batch else f"{'-':>9}"
        ratio = result["batch_over_insert"].get(n)
        ratio_text = f"{ratio:13.0f}" if ratio is not None else f"{'-':>13}"
        print(f"{n:>8} {r['median_ms']:17.2f} {r['median_cpu_ms']:9.2f} {r['max_ms']:14.2f} {b} {ratio_text}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    parser.add_argument("--sizes", default="1000,10000,100000")
    parser.add_argument("--batch", default="1000,10000")
    args = parser.parse_args()
    result = main([int(s) for s in args.sizes.split(",")], [int(s) for s in args.batch.split(",") if s])
    print_table(result)
    if args.out is not None:
        args.out.write_text(json.dumps(result, indent=2))
