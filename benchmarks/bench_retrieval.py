"""Global retrieval at 10k, 100k and 1M places: exact scan vs compressed index candidates, ms and MB.

    python -m benchmarks.bench_retrieval [--out FILE.json] [--quick] [--sizes 10000,100000,1000000]

Synthetic 1792-d (K16 x D112) VLAD descriptors on routes (benchmarks/synthetic_vlad.py), generated in
chunks so that a 1M map never sits in memory whole. Per size: one query at a time (as the pipeline asks),
median wall and CPU ms over the queries; index memory as the arrays a search reads; agreement of the
first candidate with the exact nearest neighbour, and Recall@1 of the revisited place (same route,
+-2 places). The exact scan is timed where its matrix fits (<= 100k); at 1M the exact answers come
from a streamed scan. With the real data (tests/datapaths.py): Recall@1/5/20 on GardensPoint
day_right -> night_right (EfficientNet-Lite0 VLAD-16, vocabulary fitted on day_right) of the exact and
the compressed index.
Target: <= 50 ms per query with <= 1 GB at 1M, GardensPoint Recall@1 within 1 point of exact.
"""

from __future__ import annotations

import time

import numpy as np

from vprdb.store.compressed_index import CompressedIndex
from vprdb.store.compressed_index import default_conf as compressed_conf
from vprdb.store.index import GlobalIndex

from .common import CACHE, GARDENS, gardens_available, machine, parser, print_targets, target, write_json
from .synthetic_vlad import SyntheticVlad

CANDIDATES = {
    "pca128-f32 (default)": {},
    "pca192-f32": {"dim": 192},
    "pca256-f16": {"dim": 256, "dtype": "float16"},
}
CHUNK = 50_000


def timed_queries(index, queries: np.ndarray, top_c: int = 20) -> tuple[np.ndarray, float, float]:
    index.search(queries[:1], top_c)  # warm-up (builds lazily held arrays)
    found, wall, cpu = [], [], []
    for q in queries:
        s, sc = time.perf_counter(), time.process_time()
        ids, _ = index.search(q, top_c)
        wall.append(time.perf_counter() - s)
        cpu.append(time.process_time() - sc)
        found.append(ids[0])
    return np.stack(found), 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


def even_sample(gen: SyntheticVlad, n: int, size: int, per: int = 10) -> np.ndarray:
    """`size` places in short stretches spread over the whole map, as MapStore samples every n-th place
    (a sample of a few long stretches covers a few routes only, and the coarse lists go lopsided)."""
    size = min(size, n)
    starts = np.linspace(0, n - per, max(1, size // per)).astype(int)
    return np.concatenate([gen.places(int(s), int(s) + per) for s in starts])


def run_size(n: int, num_queries: int, gen: SyntheticVlad, seed: int = 1) -> dict:
    rng = np.random.default_rng((seed, n))
    sources = np.sort(rng.choice(n, num_queries, replace=False))
    queries = gen.queries(sources)
    t0 = time.perf_counter()
    sample = even_sample(gen, n, max(compressed_conf["train_size"], compressed_conf["pca_samples"]))
    indexes = {name: CompressedIndex.fit(sample, n, conf) for name, conf in CANDIDATES.items()}
    del sample
    fit_s = time.perf_counter() - t0
    best = np.full(num_queries, np.inf)
    exact_top1 = np.zeros(num_queries, np.int64)
    keep_exact = n <= 100_000
    full = []
    for s in range(0, n, CHUNK):
        x = gen.places(s, min(s + CHUNK, n))
        d = (x * x).sum(1)[None, :] - 2.0 * (queries @ x.T)
        j = d.argmin(1)
        better = d[np.arange(num_queries), j] < best
        best[better] = d[np.arange(num_queries), j][better]
        exact_top1[better] = s + j[better]
        for index in indexes.values():
            index.add(np.arange(s, s + len(x)), x)
        if keep_exact:
            full.append(x)
    build_s = time.perf_counter() - t0
    route = gen.conf["route"]

    def recall(top1: np.ndarray) -> float:
        return float(np.mean((top1 // route == sources // route) & (np.abs(top1 - sources) <= 2)))

    rows = []
    if keep_exact:
        exact = GlobalIndex(np.arange(n), np.concatenate(full))
        del full
        found, ms, cpu_ms = timed_queries(exact, queries)
        rows.append(
            {
                "index": "exact-f32",
                "ms": ms,
                "cpu_ms": cpu_ms,
                "mb": exact.vectors.nbytes / 1e6,
                "agree@1": float(np.mean(found[:, 0] == exact_top1)),
                "recall@1": recall(found[:, 0]),
            }
        )
        del exact
    for name, index in indexes.items():
        found, ms, cpu_ms = timed_queries(index, queries)
        sizes = index.list_sizes
        rows.append(
            {
                "index": name,
                "ms": ms,
                "cpu_ms": cpu_ms,
                "mb": index.nbytes / 1e6,
                "agree@1": float(np.mean(found[:, 0] == exact_top1)),
                "recall@1": recall(found[:, 0]),
                "lists": len(sizes),
                "largest_list_over_mean": float(sizes.max() / sizes.mean()),
            }
        )
    return {
        "n": n,
        "queries": num_queries,
        "fit_s": fit_s,
        "build_s": build_s,
        "exact_recall@1": recall(exact_top1),
        "rows": rows,
    }


# ------------------------------------------------------------------------------------------ GardensPoint


def gardens_descriptors() -> tuple[np.ndarray, np.ndarray]:
    """VLAD of day_right (map) and night_right (queries), cached: encoding 400 images takes a minute."""
    cache = CACHE / "gardens_vlad_lite0_k16.npz"
    if cache.is_file():
        data = np.load(cache)
        return data["map"], data["query"]
    from vprdb.config import MapSettings
    from vprdb.pipeline import build_encoder, prepare_frame
    from vprdb.sources import open_source

    settings = MapSettings()
    encoder = build_encoder(settings, None)

    def images(folder: str) -> np.ndarray:
        return np.stack([prepare_frame(f, settings)[0] for f in open_source(str(GARDENS / folder))])

    def feats(imgs: np.ndarray) -> np.ndarray:
        return np.concatenate([encoder.features(imgs[i : i + 8]) for i in range(0, len(imgs), 8)])

    map_feats = feats(images("day_right"))
    cells = map_feats.transpose(0, 2, 3, 1).reshape(-1, map_feats.shape[1])
    encoder.fit_vocabulary(cells, seed=settings.seed)
    vlad_map = np.stack([d.vlad for d in encoder.describe(map_feats)])
    query_feats = feats(images("query"))
    vlad_query = np.stack([d.vlad for d in encoder.describe(query_feats)])
    CACHE.mkdir(parents=True, exist_ok=True)
    np.savez(cache, map=vlad_map, query=vlad_query)
    return vlad_map, vlad_query


def gardens_recall() -> dict:
    vmap, vquery = gardens_descriptors()
    n = len(vmap)
    ids = np.arange(n)
    frames = np.arange(len(vquery))
    configs = {
        "exact": GlobalIndex(ids, vmap),
        "compressed default (as forced on this map)": CompressedIndex(ids, vmap),
        "compressed pca64, probe 1/4 of lists": CompressedIndex(ids, vmap, {"dim": 64, "probe": 4}),
        "compressed pca32, probe 1/4 of lists": CompressedIndex(ids, vmap, {"dim": 32, "probe": 4}),
    }
    rows = []
    for name, index in configs.items():
        found, _ = index.search(vquery, 20)
        ok = np.abs(found - frames[:, None]) <= 2
        rows.append({"index": name, **{f"recall@{k}": float(ok[:, :k].any(1).mean()) for k in (1, 5, 20)}})
    return {"map": "day_right", "queries": "night_right", "places": n, "rows": rows}


def main(sizes: list[int], num_queries: int, gardens: bool = True) -> dict:
    gen = SyntheticVlad()
    result = {
        "benchmark": "retrieval",
        "machine": machine(),
        "candidates": CANDIDATES,
        "default_conf": compressed_conf,
        "sizes": [run_size(n, num_queries, gen) for n in sizes],
    }
    targets = []
    largest = result["sizes"][-1]
    default = next(r for r in largest["rows"] if r["index"].endswith("(default)"))
    label = f"{largest['n'] // 1000}k"
    targets.append(target(f"retrieval ms/query at {label} (compressed)", default["ms"], 50.0, "ms"))
    targets.append(target(f"index memory at {label} (compressed)", default["mb"], 1000.0, "MB"))
    if gardens and gardens_available():
        result["gardens"] = g = gardens_recall()
        exact, comp = g["rows"][0]["recall@1"], g["rows"][1]["recall@1"]
        targets.append(
            target("GardensPoint R@1 drop, exact - compressed (points)", 100 * (exact - comp), 1.0, "points")
        )
    result["targets"] = targets
    return result


def print_table(result: dict) -> None:
    m = result["machine"]
    print(
        f"global retrieval, 1792-d synthetic VLAD, C=20, one query at a time; {m['cpu']}, {m['cores']} "
        f"cores, load {m['load_avg']}"
    )
    print(f"{'N':>8} {'index':24s} {'ms':>8s} {'cpu ms':>8s} {'MB':>9s} {'agree@1':>8s} {'R@1':>6s}")
    for size in result["sizes"]:
        for r in size["rows"]:
            print(
                f"{size['n']:>8} {r['index']:24s} {r['ms']:8.2f} {r['cpu_ms']:8.2f} {r['mb']:9.1f} "
                f"{r['agree@1']:8.3f} {r['recall@1']:6.3f}"
            )
        lop = ", ".join(f"{r['largest_list_over_mean']:.1f}" for r in size["rows"] if "lists" in r)
        print(f"{'':>8} (largest coarse list / mean: {lop})")
        print(
            f"{'':>8} (exact R@1 {size['exact_recall@1']:.3f}; fit {size['fit_s']:.1f} s, "
            f"build {size['build_s']:.1f} s incl. generation)"
        )
    if "gardens" in result:
        g = result["gardens"]
        print(f"GardensPoint {g['map']} -> {g['queries']} ({g['places']} places), +-2 frames:")
        for r in g["rows"]:
            print(
                f"  {r['index']:44s} R@1 {r['recall@1']:.3f}  R@5 {r['recall@5']:.3f}  "
                f"R@20 {r['recall@20']:.3f}"
            )
    print_targets(result["targets"])


if __name__ == "__main__":
    p = parser(__doc__)
    p.add_argument("--sizes", default="10000,100000,1000000")
    p.add_argument("--queries", type=int, default=100)
    args = p.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    sizes = [10_000, 50_000] if args.quick else [int(s) for s in args.sizes.split(",")]
    res = main(sizes, 30 if args.quick else args.queries)
    print_table(res)
    write_json(res, args.out)
