"""How big a map can get: the exact utility engine against the sampled estimator.

    python -m benchmarks.bench_scale [--out FILE.json] [--sizes 10000,100000] [--sampled-sizes 1000000]
                                     [--refresh 0,2] [--grown-refresh 0,1,2,4]
                                     [--agreement 10000] [--agreement-samples 1024]
                                     [--store 10000] [--cli 10000,100000]
                                     [--pg 100000 --pg-url URL [--pg-writers 1,2,4]]
                                     [--cache-dir DIR] [--quick]

(a) insert: the utility work of one new place into a map already holding N places (synthetic places
    with real shapes, benchmarks/synthetic_vlad.py: K=16, D=112, one place a frame, P=2): median wall
    and CPU ms, the places whose rows it writes, and the peak RSS of a process that holds that state
    (each (engine, N, R) in its own process). The exact engine is given the persisted sums (no O(N^2)
    recompute); the estimator its positions, running sums and reservoir (M=1024), pre-filled in bulk,
    with R (`--refresh`) re-estimates of the stalest places after each insert.
(b) agreement at N synthetic places against the exact batch recompute: the fraction of places whose
    ES+PS kept cluster set is identical, whether the ES bins are, and the PS error; for the estimator
    run over the whole map at once (what `vprdb utility --estimator sampled` stores) and grown as an
    ingest grows it (exact up to N/5 places, then each place estimated when it comes), with each R of
    `--grown-refresh`, and as before refresh existed (R=0, ES from the sum of PS values); then each
    grown map as a query reads it (every place estimated when read, `FreshEstimates`). M: 1024 or
    `--agreement-samples`.
(c) store: a DuckDB map of N filler places (bench_pipeline's real shapes, 128 keypoints a place) under
    each engine (the estimator with each R of `--refresh`; the map is filled without refreshes, to
    save time): the start-up of an ingest (its utility state), of a query (utility view, global
    index), one 8-place batch's utility transaction, the places each batch wrote, and the map file
    size per place.
(d) the CLI (`--cli`): a sampled map of the 200 GardensPoint day_right frames, filled with filler places
    as in (c) to N (cached in `--cache-dir`), then `vprdb query` and `vprdb ingest --frame-positions` of
    the first 24 night_right frames, each a process of its own (the ingest on a copy): images/s with
    and past start-up (the run time the ingest reports), peak RSS (wait4), the query's first answer
    less its median time a frame, its retrieval ms, the map file's bytes a place; from 50k places the
    same query again on a copy that stores its compressed index (`vprdb index`, timed); and in a
    process of its own, on the ingested copy, what the ingest's start-up, its calibration and the
    query's start-up read. `--pg`: the same on PostgreSQL, the filled map copied (`vprdb copy`) into a
    fresh database of the `--pg-url` server (dropped after). `--pg-writers 1,2,4`: then W `vprdb ingest`
    processes at once into that map, each of 24 other night_right frames (one torch thread each), one
    W after another: wall from launch to the last exit, images/s in all and each writer's past its
    start-up, how often the commit order switches writer, and, polled every 20 ms, the share of the
    time a writer held the map's write lock and how many waited for it.
"""

from __future__ import annotations

import json
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from vprdb.store import EXACT_INDEX_BELOW
from vprdb.utility import (
    IncrementalUtility,
    UtilityState,
    batch_utility,
    es_bins,
    es_values,
    ps_ranking,
    ps_values,
)
from vprdb.utility.estimator import (
    FreshEstimates,
    Moments,
    SampledState,
    SampledUtility,
    batch_sampled,
    replay_sampled,
    reservoir_of,
    sampled_state,
)
from vprdb.utility.selection import select_clusters_rows

from .common import CACHE, GARDENS, REPO, machine, parser, write_json
from .synthetic_vlad import SyntheticVlad

K, D, RADIUS, SAMPLES = 16, 112, 2.0, 1024
CHUNK = 50_000


def slices_of(gen: SyntheticVlad, start: int, stop: int) -> np.ndarray:
    return gen.places(start, stop).reshape(stop - start, K, D)


def ranks_of(start: int, stop: int) -> np.ndarray:
    return np.random.default_rng((7, start, stop)).integers(-(2**63), 2**63 - 1, stop - start)


def positions_of(start: int, stop: int) -> np.ndarray:
    return np.stack([np.arange(start, stop, dtype=np.float64), np.zeros(stop - start)], 1)


# ----------------------------------------------------------------------------------------- (a) insert


def in_own_process(call: str) -> dict:
    """The JSON answer of `call`, a call of one of this module's functions, run in a process of its own
    (so that its peak RSS and timings are its own)."""
    name = call.split("(", 1)[0]
    code = f"import json; from benchmarks.bench_scale import {name}; print(json.dumps({call}))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    return json.loads(proc.stdout.splitlines()[-1])


def one_insert_run(engine: str, n: int, repeats: int, refresh: int = 0) -> dict:
    """In this process: pre-fill the state of an n-place map, time `repeats` inserts, report RSS."""
    gen = SyntheticVlad()
    probe = slices_of(gen, n, n + repeats)
    written = []
    t0 = time.perf_counter()
    if engine == "exact":
        slices = np.concatenate([slices_of(gen, s, min(n, s + CHUNK)) for s in range(0, n, CHUNK)])
        state = IncrementalUtility(
            K, RADIUS, slices, np.ones((n, K), bool), positions_of(0, n),
            np.zeros((n, K)), np.zeros(n, np.int64), np.zeros(K),
        )  # fmt: skip
        del slices

        def insert(i: int) -> None:
            update = state.add(probe[i], np.ones(K, bool), positions_of(n + i, n + i + 1)[0])
            written.append(1 + len(update.touched))
    else:
        moments = Moments.empty(K, D)
        best = (np.zeros(0, np.int64), np.zeros((0, K, D)))
        for s in range(0, n, CHUNK):
            part = slices_of(gen, s, min(n, s + CHUNK))
            moments.s1 += part.sum(0)
            moments.r1 += (part.astype(np.float64) ** 2).sum((0, 2))
            ranks = np.concatenate([best[0], ranks_of(s, s + len(part))])
            keep = np.argsort(ranks)[:SAMPLES]
            best = (ranks[keep], np.concatenate([best[1], part])[keep])
        moments.n = n
        reservoir = reservoir_of(best[0], best[0], positions_of(0, len(best[0])) + 1e9, best[1], SAMPLES)
        state = SampledUtility(K, RADIUS, positions_of(0, n), moments, reservoir, None, refresh)
        # what the ingest reads from the map: the places within 2P of a new one, the places it
        # refreshes (all estimated at n: rows 0, 1, ... come due first) and theirs
        known = {i: s for i, s in zip(range(n - 8, n), slices_of(gen, n - 8, n), strict=True)}
        front = min(n, refresh * repeats + 8)
        known.update(zip(range(front), slices_of(gen, 0, front), strict=True))
        known.update((n + i, p) for i, p in enumerate(probe))

        def insert(i: int) -> None:
            pos = positions_of(n + i, n + i + 1)[0]
            near_slices = np.stack([known[j] for j in state.near(pos)])
            rank = int(ranks_of(n + i, n + i + 1)[0])
            _, _, due = state.add(rank, probe[i], np.ones(K, bool), pos, near_slices)
            for row in due:
                near = np.stack([known[j] for j in state.near(state.positions[row])])
                state.estimate(row, known[int(row)], np.ones(K, bool), near)
            written.append(1 + len(due))

    fill_s = time.perf_counter() - t0
    wall, cpu = [], []
    for i in range(repeats):
        a, b = time.perf_counter(), time.process_time()
        insert(i)
        wall.append(time.perf_counter() - a)
        cpu.append(time.process_time() - b)
    return {
        "engine": engine,
        "n": n,
        "refresh": refresh,
        "places_written_per_insert": float(np.mean(written)),
        "median_ms": 1e3 * float(np.median(wall)),
        "median_cpu_ms": 1e3 * float(np.median(cpu)),
        "repeats": repeats,
        "fill_s": fill_s,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def inserts(sizes: list[int], sampled_sizes: list[int], refresh: list[int]) -> list[dict]:
    runs = [(e, n, r) for n in sizes for e, r in [("exact", 0)] + [("sampled", r) for r in refresh]]
    runs += [("sampled", n, r) for n in sampled_sizes for r in refresh]
    out = []
    for engine, n, r in runs:
        repeats = max(10, min(50, 500_000 // n))
        out.append(in_own_process(f"one_insert_run({engine!r}, {n}, {repeats}, {r})"))
        print(
            f"  insert {engine} N={n} R={r}: {out[-1]['median_ms']:.2f} ms, "
            f"{out[-1]['places_written_per_insert']:.1f} places written, {out[-1]['peak_rss_mb']:.0f} MB",
            flush=True,
        )
    return out


# -------------------------------------------------------------------------------------- (b) agreement


def kept(ps: np.ndarray, presence: np.ndarray, high: np.ndarray) -> np.ndarray:
    return select_clusters_rows("es+ps", ps_ranking(ps, presence), presence, high)


def read_fresh(grown: SampledState, args: tuple) -> SampledState:
    """A grown map as its readers see it (`MapStore.utility_view`): each place's PS estimated when asked
    against the grown map's running sums and reservoir; its ES sums as stored."""
    ranks, slices, presence, positions = args[:4]
    n = len(slices)
    reservoir = reservoir_of(np.arange(n), ranks, positions, slices, args[5])
    fresh = FreshEstimates(lambda rows: slices[rows], positions, presence, grown.moments, reservoir, RADIUS)
    state = sampled_state(fresh.ps(np.arange(n)), grown.state.neg_count)
    stored_es = UtilityState(state.ps_sum, state.neg_count, grown.state.es_sum)
    return SampledState(stored_es, grown.moments, np.full(n, n, np.int64))


def agreement(n: int, grown_refresh: list[int], samples: int = SAMPLES) -> dict:
    slices = slices_of(SyntheticVlad(), 0, n).astype(np.float64)
    presence = np.ones((n, K), bool)
    positions, ranks = positions_of(0, n), ranks_of(0, n)
    t0 = time.perf_counter()
    exact = batch_utility(slices, presence, positions, RADIUS)
    exact_s = time.perf_counter() - t0
    ps_exact = ps_values(exact)
    high = es_bins(es_values(exact))
    kept_exact = kept(ps_exact, presence, high)
    args = (ranks, slices, presence, positions, RADIUS, samples, n // 5)
    runs = [
        (
            "whole map at once",
            lambda: batch_sampled(np.arange(n), ranks, slices, presence, positions, RADIUS, samples),
        ),
        ("grown, before refresh (R=0, ES from PS values)", lambda: replay_sampled(*args, 0, n)),
    ]
    runs += [(f"grown, R={r}", lambda r=r: replay_sampled(*args, r)) for r in grown_refresh]
    runs += [
        (f"grown, R={r}, read as a query reads it", lambda r=r: read_fresh(replay_sampled(*args, r), args))
        for r in grown_refresh
    ]
    rows = {}
    for name, run in runs:
        t0 = time.perf_counter()
        est = run()
        seconds = time.perf_counter() - t0
        ps = ps_values(est.state)
        es_est = est.state.es_sum / (n * (n - 1.0))
        high_est = es_bins(es_est)
        rows[name] = {
            "seconds": seconds,
            "kept_identical": float((kept(ps, presence, high_est) == kept_exact).all(1).mean()),
            "kept_identical_exact_bins": float((kept(ps, presence, high) == kept_exact).all(1).mean()),
            "es_bins_identical": bool((high_est == high).all()),
            "mean_relative_ps_error": float(np.mean(np.abs(ps - ps_exact)) / np.mean(ps_exact)),
            "max_relative_ps_error": float(np.max(np.abs(ps - ps_exact) / ps_exact)),
            "max_relative_es_error": float(np.max(np.abs(es_est - es_values(exact)) / es_values(exact))),
            "oldest_estimate_fraction": float(est.estimated_at.min() / n),
        }
        print(f"  agreement {name}: {rows[name]}", flush=True)
    return {"n": n, "samples": samples, "exact_batch_s": exact_s, "estimator": rows}


# ------------------------------------------------------------------------------------------ (c) store


def store_run(n: int, folder: Path, refresh: list[int]) -> dict:
    from vprdb.config import MapSettings
    from vprdb.images import encode_jpeg
    from vprdb.pipeline import MapUtilityState, SampledMapState, switch_estimator
    from vprdb.store import MapStore

    from .bench_pipeline import filler_records

    rng = np.random.default_rng(0)
    jpeg = encode_jpeg((rng.random((60, 80, 3)) * 255).astype(np.uint8), 90)
    path = folder / "scale.vprdb"
    out = {"n": n}
    with MapStore.create(path, MapSettings(utility_estimator="sampled", utility_switch_at=None)) as store:
        with store.writer() as w:
            filler = w.ensure_traverse("filler")
        t0 = time.perf_counter()
        state = SampledMapState.load(store)
        state.engine.refresh = 0  # filled without refreshes (time); the timed batches refresh
        while state.n < n:
            state.commit(
                store, filler_records(filler, state.n, min(500, n - state.n), store.settings, jpeg, rng)
            )
        out["fill_s"] = time.perf_counter() - t0
        out["file_bytes_per_place"] = store.file_bytes() / n
        runs = [(f"sampled R={r}", SampledMapState, r) for r in refresh] + [("exact", MapUtilityState, 0)]
        for b0, (name, cls, r) in enumerate(runs):
            if name == "exact":
                t0 = time.perf_counter()
                switch_estimator(store, "exact", "benchmark")
                out["switch_to_exact_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            state = cls.load(store)
            load_s = time.perf_counter() - t0
            if name != "exact":
                state.engine.refresh = r
            commits, written = [], []
            for b in range(3):
                records = filler_records(
                    filler, (1 + b0) * 10_000_000 + 100 * b, 8, store.settings, jpeg, rng
                )
                before = state.n
                t0 = time.perf_counter()
                state.commit(store, records)
                commits.append(time.perf_counter() - t0)
                if name != "exact":  # the places whose estimate this batch made
                    written.append(int((store.place_index().estimated_at > before).sum()))
            t0 = time.perf_counter()
            view = store.utility_view()
            view_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            store.global_index()
            index_s = time.perf_counter() - t0
            out[name] = {
                "ingest_state_load_s": load_s,
                "batch_commit_ms_median": 1e3 * float(np.median(commits)),
                "query_utility_view_s": view_s,
                "query_global_index_s": index_s,
                "view_ps_bytes": int(view.ps.nbytes),
                "places_written_per_batch": written,
            }
            print(f"  store {name} N={n}: {out[name]}", flush=True)
    return out


# ------------------------------------------------------------------------------ (d) the CLI on big maps

PROBE_FRAMES = 24


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "vprdb", *args]


def seed_map(cache: Path) -> Path:
    """A sampled map of GardensPoint day_right (200 real places, the vocabulary fitted on them)."""
    path = cache / "seed.vprdb"
    if not path.exists():
        part = cache / "seed.part.vprdb"
        part.unlink(missing_ok=True)
        subprocess.run(_cli("init", str(part), "--utility-estimator", "sampled"), check=True, cwd=REPO)
        reference = GARDENS / "day_right"
        args = ("ingest", str(part), str(reference), "--traverse", "day_right", "--frame-positions")
        subprocess.run(_cli(*args), check=True, cwd=REPO)
        part.rename(path)
    return path


def filled_map(n: int, cache: Path) -> tuple[Path, dict]:
    """A map of n places: the seed's real ones, then filler places (bench_pipeline's real shapes, 128
    keypoints each, VLAD blocks drawn from the seed's real places with noise) committed through the
    estimator's ingest path without refreshes, 500 a batch. Random-direction VLADs made a filler that
    no real descriptor resembles, and a compressed index fitted on it lost the real places
    (docs/map-size.md). Cached in `cache` with how long its filling took; grown from the largest
    smaller cached map."""
    from vprdb.images import encode_jpeg
    from vprdb.pipeline import SampledMapState
    from vprdb.store import MapStore

    from .bench_pipeline import filler_records

    path, meta = cache / f"mixed_{n}.vprdb", cache / f"mixed_{n}.json"
    if path.exists() and meta.exists():
        return path, json.loads(meta.read_text())
    with MapStore.open(seed_map(cache), readonly=True) as seed:
        vectors = seed.global_index().vectors
        real = vectors.reshape(len(vectors), seed.settings.num_clusters, -1)
    blocks = real / np.maximum(np.linalg.norm(real, axis=2, keepdims=True), 1e-12)  # absent: zero
    smaller = sorted(
        (int(p.stem.split("_")[1]), p) for p in cache.glob("mixed_*.json") if int(p.stem.split("_")[1]) < n
    )
    if smaller:
        info = json.loads(smaller[-1][1].read_text())
        start = cache / f"mixed_{smaller[-1][0]}.vprdb"
    else:
        info, start = {"fill_s": 0.0, "filled": 0}, seed_map(cache)
    part = cache / f"mixed_{n}.part.vprdb"
    shutil.copyfile(start, part)
    rng = np.random.default_rng(n)
    jpeg = encode_jpeg((rng.random((60, 80, 3)) * 255).astype(np.uint8), 90)
    with MapStore.open(part) as store:
        with store.writer() as w:
            filler = w.ensure_traverse("filler")
        t0 = time.perf_counter()
        state = SampledMapState.load(store)
        state.engine.refresh = 0  # the timed ingest refreshes; filling without saves time
        before = state.n
        while state.n < n:
            count = min(500, n - state.n)
            state.commit(store, filler_records(filler, state.n, count, store.settings, jpeg, rng, blocks))
            print(f"  filling {state.n}/{n} places, {time.perf_counter() - t0:.0f} s", flush=True)
        info = {
            "fill_s": info["fill_s"] + time.perf_counter() - t0,
            "filled": info["filled"] + state.n - before,
            "places": state.n,
        }
    part.rename(path)
    meta.write_text(json.dumps(info))
    return path, info


_PEAK = (  # a small parent for the measured process: a child of a big one counts its parent's pages
    "import resource, subprocess, sys; p = subprocess.run(sys.argv[1:]); "
    "print('peak_rss_kb', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr); "
    "sys.exit(p.returncode)"
)


def _run_measured(cmd: list[str]) -> tuple[float, int, list[tuple[float, str]], str]:
    """(wall s, peak RSS bytes, stdout lines with their arrival time since the start, stderr) of a
    command, run under a small wrapper process that reports its only child's peak RSS."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(
            [sys.executable, "-c", _PEAK, *cmd], stdout=subprocess.PIPE, stderr=err, text=True, cwd=REPO
        )
        lines = [(time.perf_counter() - t0, line) for line in proc.stdout]
        proc.wait()
        wall = time.perf_counter() - t0
        err.seek(0)
        stderr = err.read()
    if proc.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {stderr[-2000:]}")
    peak_kb = int(re.findall(r"^peak_rss_kb (\d+)$", stderr, re.M)[-1])
    return wall, peak_kb * 1024, lines, stderr


def probe_folder(cache: Path) -> Path:
    """The first PROBE_FRAMES GardensPoint night_right frames (links)."""
    folder = cache / "probe"
    folder.mkdir(exist_ok=True)
    for src in sorted((GARDENS / "query").glob("*.jpg"))[:PROBE_FRAMES]:
        if not (folder / src.name).exists():
            (folder / src.name).symlink_to(src)
    return folder


def cli_run(n: int, cache: Path) -> dict:
    """`vprdb query` then `vprdb ingest` of the probe frames on a filled map of n places."""
    from vprdb.store import MapStore

    path, info = filled_map(n, cache)
    probe = probe_folder(cache)
    out = {"n": n, "fill": info, "file_bytes": path.stat().st_size}
    with MapStore.open(path, readonly=True) as store:
        out["places"] = store.place_count()
    out["file_bytes_per_place"] = out["file_bytes"] / out["places"]
    load = [os.getloadavg()[0]]

    out["query"] = query_run(str(path), probe)
    load.append(os.getloadavg()[0])
    print(f"  query N={out['places']}: {out['query']}", flush=True)
    if out["places"] >= EXACT_INDEX_BELOW:  # the same query once the map stores its compressed index
        stored = cache / f"indexed_{n}.vprdb"
        shutil.copyfile(path, stored)
        try:
            out.update(indexed_query_run(str(stored), probe))
        finally:
            stored.unlink(missing_ok=True)
        load.append(os.getloadavg()[0])

    target = cache / f"ingest_{n}.vprdb"  # the cached map stays as it was filled
    shutil.copyfile(path, target)
    try:
        out["ingest"] = ingest_run(str(target), probe)
    finally:
        target.unlink(missing_ok=True)
    load.append(os.getloadavg()[0])
    out["load_avg_1min"] = load
    return out


def writer_folders(cache: Path, count: int) -> list[Path]:
    """`count` folders of PROBE_FRAMES night_right frames each (links), none shared with the probe or
    each other: a frame already in the map would be skipped as a duplicate."""
    frames = sorted((GARDENS / "query").glob("*.jpg"))
    if PROBE_FRAMES * (count + 1) > len(frames):
        need = PROBE_FRAMES * (count + 1)
        raise SystemExit(f"{count} writer folders need {need} frames, {len(frames)} here")
    folders = []
    for k in range(count):
        folder = cache / f"writer_{k}"
        folder.mkdir(exist_ok=True)
        for src in frames[PROBE_FRAMES * (k + 1) : PROBE_FRAMES * (k + 2)]:
            if not (folder / src.name).exists():
                (folder / src.name).symlink_to(src)
        folders.append(folder)
    return folders


def writers_run(url: str, folders: list[Path], name: str) -> dict:
    """len(folders) `vprdb ingest` processes at once into the PostgreSQL map at `url`, each its own
    traverse, the map's advisory write lock polled while they run."""
    import sqlalchemy as sa

    from vprdb.store.mapstore import PG_WRITE_LOCK_KEY

    env = {**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "200"}
    engine = sa.create_engine(url, isolation_level="AUTOCOMMIT")
    lock = sa.text(
        "SELECT count(*) FILTER (WHERE granted), count(*) FILTER (WHERE NOT granted) FROM pg_locks "
        "WHERE locktype = 'advisory' AND classid::bigint = :hi AND objid::bigint = :lo AND objsubid = 1"
    )  # a bigint advisory key shows as its high and low 32 bits
    key = {"hi": PG_WRITE_LOCK_KEY >> 32, "lo": PG_WRITE_LOCK_KEY & 0xFFFFFFFF}
    with engine.connect() as conn:
        first_id = conn.execute(sa.text("SELECT coalesce(max(id), 0) FROM places")).scalar_one()
        held, waiting = [], []
        t0 = time.perf_counter()
        procs = [
            subprocess.Popen(
                _cli("ingest", url, str(f), "--traverse", f"{name}_{k}", "--frame-positions"),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
                cwd=REPO,
                env=env,
            )
            for k, f in enumerate(folders)
        ]
        while any(p.poll() is None for p in procs):
            g, w = conn.execute(lock, key).one()
            held.append(g > 0)
            waiting.append(w)
            time.sleep(0.02)
        wall = time.perf_counter() - t0
        order = conn.execute(
            sa.text("SELECT traverse_id FROM places WHERE id > :first ORDER BY id"), {"first": first_id}
        ).scalars()
        order = np.array(list(order))
    engine.dispose()
    counts, rates = [], []
    for p in procs:
        err = p.stderr.read()
        if p.returncode:
            raise RuntimeError(f"a writer failed ({p.returncode}): {err[-2000:]}")
        found = re.search(r"ingested (\d+), .* in ([\d.]+) s", err)
        counts.append(int(found.group(1)))
        rates.append(int(found.group(1)) / float(found.group(2)))
    out = {
        "writers": len(folders),
        "frames": sum(counts),
        "wall_s": wall,
        "aggregate_img_per_s": sum(counts) / wall,
        "writer_img_per_s_past_startup": rates,
        "commit_order_switches": int(np.count_nonzero(np.diff(order))) if len(order) else 0,
        "lock_held_share": float(np.mean(held)) if held else 0.0,
        "writers_waiting_mean": float(np.mean(waiting)) if waiting else 0.0,
    }
    print(f"  {len(folders)} PostgreSQL writer(s): {out}", flush=True)
    return out


def pg_run(n: int, cache: Path, server: str, writers: tuple[int, ...] = ()) -> dict:
    """The same on PostgreSQL: the filled map of n places copied (`vprdb copy`) into a fresh database
    of the server at `server` (an URL whose user may create databases), measured, then dropped."""
    import sqlalchemy as sa

    path, _ = filled_map(n, cache)
    probe = probe_folder(cache)
    name = f"vprdb_scale_{n}"
    admin = sa.create_engine(server, isolation_level="AUTOCOMMIT")
    url = sa.make_url(server).set(database=name).render_as_string(hide_password=False)
    with admin.connect() as conn:
        conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
    try:
        t0 = time.perf_counter()
        subprocess.run(_cli("copy", str(path), url), check=True, capture_output=True, cwd=REPO)
        out = {"n": n, "backend": "postgresql", "copy_s": time.perf_counter() - t0}
        with admin.connect() as conn:
            size = conn.execute(sa.text(f"SELECT pg_database_size('{name}')")).scalar_one()
        out["places"] = n
        out["file_bytes_per_place"] = size / n
        load = [os.getloadavg()[0]]
        out["query"] = query_run(url, probe)
        load.append(os.getloadavg()[0])
        print(f"  PostgreSQL query N={n}: {out['query']}", flush=True)
        if n >= EXACT_INDEX_BELOW:
            out.update(indexed_query_run(url, probe))
            load.append(os.getloadavg()[0])
        out["ingest"] = ingest_run(url, probe)
        load.append(os.getloadavg()[0])
        folders = iter(writer_folders(cache, sum(writers)))
        out["writers"] = []
        for w in writers:  # one map, grown by each run: 24 W places on 100k change nothing measured
            out["writers"].append(writers_run(url, [next(folders) for _ in range(w)], f"w{w}"))
            load.append(os.getloadavg()[0])
        out["load_avg_1min"] = load
    finally:
        with admin.connect() as conn:
            conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()
    return out


def indexed_query_run(target: str, probe: Path) -> dict:
    """`vprdb index` on a map (timed), then the query of `query_run` again."""
    t0 = time.perf_counter()
    subprocess.run(_cli("index", target), check=True, capture_output=True, cwd=REPO)
    out = {"index_store_s": time.perf_counter() - t0, "query_stored_index": query_run(target, probe)}
    print(f"  query, index stored: {out['query_stored_index']}", flush=True)
    return out


def ingest_run(target: str, probe: Path) -> dict:
    """`vprdb ingest` of the probe frames into a map (which it changes): images/s with and past its
    start-up, peak RSS, and in a process of its own what its start-up and its end read."""
    args = ("ingest", target, str(probe), "--traverse", "probe", "--frame-positions")
    wall, rss, _, stderr = _run_measured(_cli(*args))
    run_s = float(re.search(r"ingested \d+, .* in ([\d.]+) s", stderr).group(1))
    out = {
        "frames": PROBE_FRAMES,
        "wall_s": wall,
        "run_s": run_s,
        "peak_rss_bytes": rss,
        "rate_with_startup": PROBE_FRAMES / wall,
        "rate_past_startup": PROBE_FRAMES / run_s,
        "startup_and_calibration_s": wall - run_s,
    }
    out.update(in_own_process(f"ingest_phases({target!r})"))
    print(f"  ingest: {out}", flush=True)
    return out


def query_run(target: str, probe: Path) -> dict:
    """`vprdb query` of the probe frames as a process of its own: its start-up, RSS, times a frame."""
    wall, rss, lines, _ = _run_measured(_cli("query", target, str(probe)))
    answers = [json.loads(line) for _, line in lines if line.startswith("{")]
    per_frame = float(np.median([a["timings_ms"]["total"] for a in answers[1:]])) / 1e3
    first = next(t for t, line in lines if line.startswith("{"))
    return {
        "frames": len(answers),
        "wall_s": wall,
        "peak_rss_bytes": rss,
        "first_answer_s": first,
        "per_frame_s_median": per_frame,
        "startup_s": first - per_frame,
        "retrieve_ms_median": float(np.median([a["timings_ms"]["retrieve"] for a in answers])),
        "load_ms_median": float(np.median([a["timings_ms"]["load"] for a in answers])),
        "timings_ms_median": {
            k: float(np.median([a["timings_ms"][k] for a in answers[1:]])) for k in answers[0]["timings_ms"]
        },
        "answers": [a["place"]["id"] for a in answers],
    }


def ingest_phases(path: Path | str) -> dict:
    """In this process, on the map an ingest just grew: what its start-up and its end read from the map
    (the estimator's state, the calibration's wrong pairs), and the query's global index."""
    from vprdb.pipeline import load_state
    from vprdb.pipeline.calibration import measure_calibration
    from vprdb.pipeline.components import build_matcher
    from vprdb.store import MapStore

    with MapStore.open(path, readonly=True) as store:
        t0 = time.perf_counter()
        load_state(store)
        t1 = time.perf_counter()
        measure_calibration(store, build_matcher(store.settings.matcher, store.settings))
        t2 = time.perf_counter()
        store.utility_view()
        t3 = time.perf_counter()
        store.global_index()
        t4 = time.perf_counter()
    return {
        "state_load_s": t1 - t0,
        "calibration_s": t2 - t1,
        "utility_view_s": t3 - t2,
        "global_index_s": t4 - t3,
    }


def main(
    sizes,
    sampled_sizes,
    refresh,
    agreement_n,
    grown_refresh,
    store_n,
    cli_sizes=(),
    cache=None,
    pg_sizes=(),
    pg=None,
    pg_writers=(),
    agreement_samples=SAMPLES,
) -> dict:
    result = {"benchmark": "scale", "machine": machine()}
    result["insert"] = inserts(sizes, sampled_sizes, refresh)
    if agreement_n:
        result["agreement"] = agreement(agreement_n, grown_refresh, agreement_samples)
    if store_n:
        CACHE.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=CACHE) as tmp:
            result["store"] = store_run(store_n, Path(tmp), refresh)
    if cli_sizes:
        cache.mkdir(parents=True, exist_ok=True)
        result["cli"] = [cli_run(n, cache) for n in cli_sizes]
    if pg_sizes:
        cache.mkdir(parents=True, exist_ok=True)
        result["cli"] = [*result.get("cli", []), *(pg_run(n, cache, pg, pg_writers) for n in pg_sizes)]
    result["machine_after"] = machine()
    return result


def print_table(result: dict) -> None:
    m = result["machine"]
    print(
        f"utility at scale; {m['cpu']}, {m['cores']} cores, "
        f"load {m['load_avg']} -> {result['machine_after']['load_avg']}"
    )
    print(
        f"{'engine':>8} {'N':>9} {'R':>3} {'insert ms':>10} {'(cpu ms)':>9} {'places written':>15} "
        f"{'peak RSS MB':>12}"
    )
    for r in result["insert"]:
        print(
            f"{r['engine']:>8} {r['n']:>9} {r['refresh']:>3} {r['median_ms']:10.2f} "
            f"{r['median_cpu_ms']:9.2f} {r['places_written_per_insert']:15.1f} {r['peak_rss_mb']:12.0f}"
        )
    if "agreement" in result:
        a = result["agreement"]
        print(f"agreement with the exact engine at {a['n']} places (M={a['samples']}):")
        for name, r in a["estimator"].items():
            print(
                f"  {name:46s} kept ES+PS sets identical {r['kept_identical']:.4f}, ES bins "
                f"{'identical' if r['es_bins_identical'] else 'DIFFERENT'}, PS error mean "
                f"{r['mean_relative_ps_error']:.2e} max {r['max_relative_ps_error']:.2e}, oldest "
                f"estimate at {r['oldest_estimate_fraction']:.2f} N"
            )
    if "store" in result:
        s = result["store"]
        print(f"DuckDB map of {s['n']} filler places ({s['file_bytes_per_place'] / 1e3:.1f} kB a place):")
        for engine in [k for k in s if k == "exact" or k.startswith("sampled")]:
            r = s[engine]
            print(
                f"  {engine:12s} ingest start {r['ingest_state_load_s']:.2f} s, 8-place batch "
                f"{r['batch_commit_ms_median']:.0f} ms; query utility view "
                f"{r['query_utility_view_s']:.2f} s, "
                f"global index {r['query_global_index_s']:.2f} s"
                + (f"; places written a batch {r['places_written_per_batch']}" if engine != "exact" else "")
            )

    for r in result.get("cli", []):
        q, i = r["query"], r["ingest"]
        made = f"copied in {r['copy_s']:.0f} s" if "copy_s" in r else f"filled in {r['fill']['fill_s']:.0f} s"
        print(
            f"CLI on {r['places']} places, {r.get('backend', 'duckdb')} "
            f"({r['file_bytes_per_place'] / 1e3:.1f} kB a place; {made}): "
            f"ingest {i['rate_with_startup']:.2f} img/s with start-up, "
            f"{i['rate_past_startup']:.2f} past it, start-up + calibration "
            f"{i['startup_and_calibration_s']:.1f} s, peak RSS {i['peak_rss_bytes'] / 2**20:.0f} MB; "
            f"query start-up {q['startup_s']:.1f} s, "
            f"peak RSS {q['peak_rss_bytes'] / 2**20:.0f} MB, retrieval {q['retrieve_ms_median']:.2f} ms a "
            f"frame, {q['per_frame_s_median'] * 1e3:.0f} ms a frame in all; load {r['load_avg_1min']}"
        )
        for w in r.get("writers", []):
            print(
                f"  {w['writers']} writer(s) at once: {w['frames']} frames in {w['wall_s']:.1f} s, "
                f"{w['aggregate_img_per_s']:.2f} img/s in all, each past start-up "
                f"{', '.join(f'{v:.2f}' for v in w['writer_img_per_s_past_startup'])}; write lock held "
                f"{100 * w['lock_held_share']:.0f}% of the time, {w['writers_waiting_mean']:.2f} waiting "
                f"on average; {w['commit_order_switches']} writer switches in commit order"
            )
        if "query_stored_index" in r:
            s = r["query_stored_index"]
            same = "the same" if s["answers"] == q["answers"] else "other"
            print(
                f"  with the index stored (`vprdb index`, {r['index_store_s']:.1f} s): query start-up "
                f"{s['startup_s']:.1f} s, peak RSS {s['peak_rss_bytes'] / 2**20:.0f} MB, retrieval "
                f"{s['retrieve_ms_median']:.2f} ms a frame, {same} answers"
            )


if __name__ == "__main__":
    p = parser(__doc__)
    p.add_argument("--sizes", default="10000,100000", help="N for both engines in (a)")
    p.add_argument("--sampled-sizes", default="1000000", help="N for the estimator only in (a)")
    p.add_argument("--refresh", default="0,2", help="R of the estimator's inserts in (a)")
    p.add_argument("--agreement", type=int, default=10_000, help="N of (b); 0 leaves it out")
    p.add_argument("--grown-refresh", default="0,1,2,4", help="R of the grown maps in (b)")
    p.add_argument("--agreement-samples", type=int, default=SAMPLES, help="reservoir size M of (b)")
    p.add_argument("--store", type=int, default=10_000, help="N of (c); 0 leaves it out")
    p.add_argument("--cli", default="", help="N of (d): `vprdb ingest` and `vprdb query` on maps of N places")
    p.add_argument("--pg", default="", help="N of (d) again on PostgreSQL (a copy of the filled DuckDB map)")
    p.add_argument(
        "--pg-url",
        default=os.environ.get("VPRDB_BENCH_PG_URL", ""),
        help="a PostgreSQL server for --pg, as an URL whose user may create databases (VPRDB_BENCH_PG_URL)",
    )
    p.add_argument("--pg-writers", default="", help="W of several writers at once on the --pg map")
    p.add_argument(
        "--cache-dir",
        type=Path,
        default=Path(tempfile.gettempdir()) / "vprdb-scale",
        help="where (d) keeps its filled maps (a 100k map takes ~7 GB)",
    )
    args = p.parse_args()
    if args.pg and not args.pg_url:
        p.error("--pg needs --pg-url (or VPRDB_BENCH_PG_URL)")
    ints = lambda text: [int(v) for v in text.split(",") if v]  # noqa: E731
    if args.quick:
        res = main([2000], [], [0, 2], 1000, [0, 2], 600)
    else:
        res = main(
            ints(args.sizes),
            ints(args.sampled_sizes),
            ints(args.refresh),
            args.agreement,
            ints(args.grown_refresh),
            args.store,
            ints(args.cli),
            args.cache_dir,
            ints(args.pg),
            args.pg_url,
            tuple(ints(args.pg_writers)),
            args.agreement_samples,
        )
    print_table(res)
    write_json(res, args.out)
