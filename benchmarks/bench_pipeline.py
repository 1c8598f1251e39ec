"""The pipeline end to end: streaming query latency, ES+PS vs vanilla matching, ingest vs map size, RSS.

    python -m benchmarks.bench_pipeline [--out FILE.json] [--quick] [--frames 60] [--sizes 0,1000,5000,10000]
                                        [--ingest-only]

(a) A map of GardensPoint day_right (built once with the Ingestor, cached under artifacts/bench_cache),
    queried with night_right frames one by one (`localize_frames`, ES+PS, C=20): median end-to-end per
    frame against the two network passes alone, sustained frames/s over the stream, per-stage medians.
    Without the real data (tests/datapaths.py): the synthetic street (vprdb.synthetic.write_demo, 80 frames).
(b) `evaluate` with modes vanilla and es+ps over every query: matching time ratio, storage, Recall@1.
(c) Ingest of 24 real frames into maps pre-filled with N synthetic places (real shapes: 1792-d VLAD,
    (16, 112) residuals, 30x40 cluster map; 128 keypoints x 64-d instead of 2048 per filler place and an
    80x60 JPEG, to keep a 10k map near 300 MB), stored through `MapUtilityState.commit` (MapWriter
    .add_places with exact IncrementalUtility sums). Rate = frames / (Ingestor start-up + run).
    `--ingest-only` runs (c) alone.
(d) Peak RSS of a `vprdb query` process over 10 frames against the largest of those maps.
(e) The incremental utility update at 100k and the batch ratio at 10k: benchmarks.bench_utility.
"""

from __future__ import annotations

import csv
import hashlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vprdb.config import MapSettings, QuerySettings
from vprdb.evaluate import evaluate, load_ground_truth
from vprdb.images import encode_jpeg
from vprdb.pipeline import Ingestor, Localizer, MapUtilityState, localize_frames
from vprdb.sources import open_source
from vprdb.store import MapStore, PlaceRecord
from vprdb.types import GlobalDescription, LocalFeatures

from . import bench_utility
from .common import (
    CACHE,
    GARDENS,
    REPO,
    gardens_available,
    machine,
    parser,
    print_targets,
    target,
    write_json,
)

STAGES = ("decode", "global", "local", "retrieve", "load", "match", "score", "total")
FILLER_KEYPOINTS = 128


# ------------------------------------------------------------------------------------------------ data


def dataset(quick: bool) -> dict:
    """Map folder, query folder and an index ground-truth CSV: GardensPoint, else the synthetic street."""
    if gardens_available() and not quick:
        gt = CACHE / "gardens_night_right_gt.csv"
        if not gt.is_file():
            CACHE.mkdir(parents=True, exist_ok=True)
            with gt.open("w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(("query_image", "reference_index"))
                w.writerows((f"Image{i:03d}.jpg", i) for i in range(200))
        return {
            "name": "gardens day_right -> night_right",
            "map": GARDENS / "day_right",
            "query": GARDENS / "query",
            "gt": gt,
            "key": "gardens_day_right",
        }
    from vprdb.synthetic import StreetConfig, write_demo

    frames = 24 if quick else 80
    folder = CACHE / f"street_{frames}"
    if not (folder / "ground_truth.csv").is_file():
        write_demo(folder, StreetConfig(seed=0, num_frames=frames))
    return {
        "name": f"synthetic street, {frames} frames",
        "map": folder / "reference",
        "query": folder / "query",
        "gt": folder / "ground_truth.csv",
        "key": f"street_{frames}",
    }


def reference_map(data: dict) -> tuple[Path, dict]:
    """The cached map of the reference traverse and the ingest report of its build."""
    path = CACHE / f"{data['key']}.vprdb"
    info = path.with_suffix(".json")
    if path.is_file() and info.is_file():
        return path, json.loads(info.read_text())
    for stale in (path, Path(f"{path}.wal")):
        stale.unlink(missing_ok=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    with MapStore.create(path, MapSettings()) as store:
        rep = Ingestor(store).run(open_source(str(data["map"])), "reference")
    report = {"ingested": rep.ingested, "seconds": rep.seconds, "rate": rep.rate}
    info.write_text(json.dumps(report))
    return path, report


# --------------------------------------------------------------------------------------- (a) streaming


def streaming(map_path: Path, query: Path, frames: int, estimator: str | None = None) -> dict:
    with MapStore.open(map_path, readonly=True) as store, store.hold():
        localizer = Localizer(store, QuerySettings(estimator=estimator))
        source = list(open_source(str(query)))[:frames]
        # warm-up: the first pass pays for lazy initialisation in torch and OpenCV
        next(localize_frames(localizer, source[:1]))
        timings = []
        start = time.perf_counter()
        for _, result, error in localize_frames(localizer, source):
            if error is None:
                timings.append(result.timings_ms)
        wall = time.perf_counter() - start
        localizer.close()
    med = {k: float(np.median([t[k] for t in timings])) for k in STAGES}
    nets = float(np.median([t["global"] + t["local"] for t in timings]))
    return {
        "frames": len(timings),
        "median_ms": med,
        "networks_ms": nets,
        "fps": len(timings) / wall,
        "ratio": med["total"] / nets,
        "estimator": estimator or "ransac",
    }


# ------------------------------------------------------------------------------------- (b) ES+PS time


def matching(map_path: Path, data: dict, queries: int | None, estimator: str | None = None) -> dict:
    with MapStore.open(map_path, readonly=True) as store, store.hold():
        frames = list(open_source(str(data["query"])))[:queries]
        report = evaluate(
            store,
            frames,
            load_ground_truth(data["gt"]),
            tolerance=2,
            modes=("vanilla", "es+ps"),
            estimator=estimator,
        )
    rows = [r.as_dict() | {"match_ms": r.match_ms} for r in report.rows]
    es = next(r for r in report.rows if r.mode == "es+ps")
    return {
        "queries": report.queries,
        "rows": rows,
        "time_ratio": es.time,
        "storage": es.storage,
        "estimator": estimator or "ransac",
    }


# ----------------------------------------------------------------------------------------- (c) ingest


def filler_records(
    traverse_id: int,
    start: int,
    count: int,
    settings: MapSettings,
    jpeg: bytes,
    rng: np.random.Generator,
    blocks: np.ndarray | None = None,
) -> list[PlaceRecord]:
    """Synthetic places of real shapes. `blocks` (M, K, D): real places' per-cluster VLAD blocks; each
    filler place's block k is then a random one of theirs plus noise as strong, so that the filler
    spans the directions of real descriptors (a global index fitted on it represents real places)
    without repeating any one place. None: every block a random direction."""
    k, d = settings.num_clusters, 112
    out = []
    for i in range(start, start + count):
        residuals = rng.standard_normal((k, d)).astype(np.float32)
        if blocks is not None:
            residuals = blocks[rng.integers(0, len(blocks), k), np.arange(k)] + residuals / np.sqrt(d)
        vlad = residuals / np.linalg.norm(residuals, axis=1, keepdims=True)
        vlad = (vlad / np.sqrt(k)).reshape(-1)
        n = FILLER_KEYPOINTS
        desc = rng.standard_normal((n, 64)).astype(np.float32)
        feats = LocalFeatures(
            (rng.random((n, 2)) * [settings.width, settings.height]).astype(np.float32),
            desc / np.linalg.norm(desc, axis=1, keepdims=True),
            rng.random(n).astype(np.float32),
        )
        out.append(
            PlaceRecord(
                traverse_id,
                i,
                jpeg,
                f"filler/{i:06d}.jpg",
                hashlib.sha256(f"filler{i}".encode()).hexdigest(),
                float(i),
                0.0,
                None,
                None,
                None,
                GlobalDescription(
                    vlad, residuals, np.ones(k, bool), rng.integers(0, k, (30, 40)).astype(np.int16)
                ),
                feats,
                rng.integers(0, k, n).astype(np.int16),
                np.zeros(k),
                0,
            )
        )
    return out


def fill(
    store: MapStore,
    state: MapUtilityState,
    target_n: int,
    traverse_id: int,
    jpeg: bytes,
    rng: np.random.Generator,
    batch: int = 500,
) -> float:
    start = time.perf_counter()
    while state.n < target_n:
        count = min(batch, target_n - state.n)
        records = filler_records(traverse_id, state.n + 1_000_000, count, store.settings, jpeg, rng)
        state.commit(store, records)
    return time.perf_counter() - start


def ingest_scaling(sizes: list[int], probe: list, vocabulary: np.ndarray, folder: Path) -> tuple[dict, Path]:
    rng = np.random.default_rng(0)
    jpeg = encode_jpeg((rng.random((60, 80, 3)) * 255).astype(np.uint8), 90)
    path = folder / "scaling.vprdb"
    rows = []
    # the exact engine at every size, past the default switch too (bench_scale measures the estimator)
    with MapStore.create(path, MapSettings(utility_switch_at=None)) as store:
        with store.writer() as w:
            w.set_vocabulary(vocabulary)
            filler = w.ensure_traverse("filler")
        for n in sizes:
            state = MapUtilityState.load(store)
            fill_s = fill(store, state, n, filler, jpeg, rng) if n > state.n else 0.0
            t0 = time.perf_counter()
            ingestor = Ingestor(store)
            t1 = time.perf_counter()
            rep = ingestor.run(probe, f"probe_{n}")
            t2 = time.perf_counter()
            rows.append(
                {
                    "n": n,
                    "places_before": state.n,
                    "frames": rep.ingested,
                    "startup_s": t1 - t0,
                    "run_s": t2 - t1,
                    "rate": rep.ingested / (t2 - t0),
                    "ms_per_place": 1e3 * (t2 - t0) / max(rep.ingested, 1),
                    "fill_s": fill_s,
                    "load_s": rep.load_seconds,
                    "steady_rate": rep.ingested / max(t2 - t1 - rep.load_seconds, 1e-9),
                }
            )
        places = store.place_count()
    return {"filler_keypoints": FILLER_KEYPOINTS, "rows": rows, "places": places}, path


# ---------------------------------------------------------------------------------------------- (d) RSS


def query_rss(map_path: Path, query: Path, every: int) -> dict:
    """Peak RSS of a fresh `vprdb query` process (ru_maxrss of a wrapper's only child)."""
    code = (
        "import resource, subprocess, sys; "
        "p = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL); "
        "print(p.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)"
    )
    cmd = [
        sys.executable,
        "-c",
        code,
        sys.executable,
        "-m",
        "vprdb",
        "query",
        str(map_path),
        str(query),
        "--every",
        str(every),
    ]
    start = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, check=True).stdout.split()
    seconds = time.perf_counter() - start
    return {"returncode": int(out[0]), "peak_rss_mb": int(out[1]) / 1024, "seconds": seconds}


# ------------------------------------------------------------------------------------------------ main


def ingest_targets(rows: list[dict], sizes: list[int]) -> list[dict]:
    return [
        target(
            f"ingest: slowest rate up to {sizes[-1]} places",
            min(r["rate"] for r in rows),
            4.0,
            "img/s",
            higher_is_better=True,
        ),
        target(
            f"ingest: slowest steady rate up to {sizes[-1]} places",
            min(r["steady_rate"] for r in rows),
            4.0,
            "img/s",
            higher_is_better=True,
        ),
        target(
            "ingest: growth exponent of the per-place time in N",
            growth_exponent(rows),
            1.0,
            "(t(N) - t(0) ~ N^b)",
        ),
    ]


def ingest_only(quick: bool, sizes: list[int]) -> dict:
    """(c) alone: the reference map gives the vocabulary and the probe frames."""
    data = dataset(quick)
    map_path, build = reference_map(data)
    result = {"benchmark": "pipeline", "machine": machine(), "data": data["name"], "reference_build": build}
    with MapStore.open(map_path, readonly=True) as store:
        vocabulary = store.vocabulary()
    probe = list(open_source(str(data["map"])))[: 8 if quick else 24]
    with tempfile.TemporaryDirectory(dir=CACHE) as tmp:
        result["ingest"], _ = ingest_scaling(sizes, probe, vocabulary, Path(tmp))
    result["targets"] = ingest_targets(result["ingest"]["rows"], sizes)
    return result


def main(quick: bool, frames: int, sizes: list[int]) -> dict:
    data = dataset(quick)
    map_path, build = reference_map(data)
    result = {"benchmark": "pipeline", "machine": machine(), "data": data["name"], "reference_build": build}
    result["streaming"] = s = streaming(map_path, data["query"], frames)
    result["streaming_usac"] = su = streaming(map_path, data["query"], frames, "usac_accurate")
    result["matching"] = m = matching(map_path, data, 20 if quick else None)
    result["matching_usac"] = mu = matching(map_path, data, 20 if quick else None, "usac_accurate")
    with MapStore.open(map_path, readonly=True) as store:
        vocabulary = store.vocabulary()
    probe = list(open_source(str(data["map"])))[: 8 if quick else 24]
    with tempfile.TemporaryDirectory(dir=CACHE) as tmp:
        result["ingest"], scaling_map = ingest_scaling(sizes, probe, vocabulary, Path(tmp))
        result["rss"] = r = query_rss(scaling_map, data["query"], 20)
        r["places"] = result["ingest"]["places"]
    inserts, batches = ([1_000], [1_000]) if quick else ([10_000, 100_000], [10_000])
    result["utility"] = u = bench_utility.main(inserts, batches)
    ingest = result["ingest"]["rows"]
    t = [
        target("query: median end-to-end / network passes", s["ratio"], 1.3, "x"),
        target("query: sustained frames/s", s["fps"], 4.0, "fps", higher_is_better=True),
        target("query, usac: median end-to-end / network passes", su["ratio"], 1.3, "x"),
        target("query, usac: sustained frames/s", su["fps"], 4.0, "fps", higher_is_better=True),
        target("matching time ES+PS / vanilla", m["time_ratio"], 0.8, "x"),
        target("matching time ES+PS / vanilla, usac", mu["time_ratio"], 0.8, "x"),
        *ingest_targets(ingest, sizes),
        target(f"query process peak RSS, {r['places']} places", r["peak_rss_mb"], 2048.0, "MB"),
    ]
    n_ins = u["insert"][-1]
    t.append(target(f"utility insert at {n_ins['n']} places", n_ins["median_ms"], 100.0, "ms"))
    for n, ratio in u["batch_over_insert"].items():
        t.append(target(f"utility batch / insert at {n} places", ratio, 1000.0, "x", higher_is_better=True))
    result["targets"] = t
    return result


def growth_exponent(rows: list[dict]) -> float:
    """b in t(N) - t(0) ~ N^b between the smallest and the largest pre-filled map (0: no growth)."""
    t0 = rows[0]["ms_per_place"]
    grown = [(r["places_before"], r["ms_per_place"] - t0) for r in rows[1:] if r["places_before"] > 0]
    if len(grown) < 2 or grown[0][1] <= 0 or grown[-1][1] <= 0:
        return 0.0
    (n1, d1), (n2, d2) = grown[0], grown[-1]
    return float(np.log(d2 / d1) / np.log(n2 / n1))


def print_table(result: dict) -> None:
    m = result["machine"]
    print(f"pipeline on {result['data']}; {m['cpu']}, {m['cores']} cores, load {m['load_avg']}")
    b = result["reference_build"]
    print(f"reference map build: {b['ingested']} places at {b['rate']:.2f} img/s")
    if "streaming" not in result:  # --ingest-only
        print_ingest(result["ingest"])
        print_targets(result["targets"])
        return
    for s in (result["streaming"], result["streaming_usac"]):
        print(
            f"(a) streaming, {s['frames']} frames, ES+PS, C=20, {s['estimator']}: {s['fps']:.2f} frames/s "
            f"sustained; median ms per stage:"
        )
        print("    " + " ".join(f"{k:>9s}" for k in STAGES) + f" {'networks':>9s}")
        print("    " + " ".join(f"{s['median_ms'][k]:9.1f}" for k in STAGES) + f" {s['networks_ms']:9.1f}")
    for mm in (result["matching"], result["matching_usac"]):
        print(f"(b) matching, {mm['queries']} queries, {mm['estimator']}:")
        for r in mm["rows"]:
            print(
                f"    {r['mode']:8s} R@1 {r['recall@1']:.3f}  storage {r['storage']:.3f}  "
                f"time {r['time']:.3f}  match {r['match_ms']:.0f} ms/query"
            )
    print_ingest(result["ingest"])
    r = result["rss"]
    print(
        f"(d) `vprdb query` on {r['places']} places: peak RSS {r['peak_rss_mb']:.0f} MB "
        f"(exit {r['returncode']}, {r['seconds']:.1f} s)"
    )
    print("(e) utility (benchmarks.bench_utility):")
    bench_utility.print_table(result["utility"])
    print_targets(result["targets"])


def print_ingest(ingest: dict) -> None:
    print(
        f"(c) ingest of real frames into pre-filled maps ({ingest['filler_keypoints']} keypoints "
        "per filler place):"
    )
    print(
        f"    {'N':>7} {'frames':>6} {'startup s':>9} {'run s':>7} {'img/s':>6} {'ms/place':>9} "
        f"{'load s':>7} {'steady img/s':>12} {'fill s':>7}"
    )
    for r in ingest["rows"]:
        print(
            f"    {r['places_before']:>7} {r['frames']:>6} {r['startup_s']:9.2f} {r['run_s']:7.2f} "
            f"{r['rate']:6.2f} {r['ms_per_place']:9.1f} {r['load_s']:7.2f} {r['steady_rate']:12.2f} "
            f"{r['fill_s']:7.1f}"
        )


if __name__ == "__main__":
    p = parser(__doc__)
    p.add_argument("--frames", type=int, default=60, help="query frames streamed in (a)")
    p.add_argument("--sizes", default="0,1000,5000,10000", help="pre-filled map sizes for (c)")
    p.add_argument("--ingest-only", action="store_true", help="run (c) alone")
    args = p.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    sizes = [0, 200] if args.quick else [int(v) for v in args.sizes.split(",")]
    if args.ingest_only:
        res = ingest_only(args.quick, sizes)
    else:
        res = main(args.quick, 8 if args.quick else args.frames, sizes)
    print_table(res)
    write_json(res, args.out)
