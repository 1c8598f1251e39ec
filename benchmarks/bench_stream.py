"""`vprdb query` speed, old and new defaults side by side: frames/s and per-stage medians per frame.

    python -m benchmarks.bench_stream MAP QUERY_FOLDER [--frames 200] [--out FILE.json]

Each configuration streams the same frames through `answer_stream` (what `vprdb query` runs), after one
warm-up frame, in alternation with the others so that a busy machine slows them alike: single frame
and `--sequence`, with RANSAC (the paper's) and USAC_ACCURATE, verifying all candidates or (with
`--sequence`) only those a trusted track finds plausible. Rates are frames over wall time; "verified"
is the mean number of candidates matched per frame.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vprdb.config import QuerySettings, SequenceSettings
from vprdb.pipeline import Localizer, TrajectoryTracker, answer_stream
from vprdb.sources import open_source
from vprdb.store import MapStore

from .common import machine, write_json

STAGES = ("decode", "global", "local", "retrieve", "load", "match", "score", "total")


@dataclass(frozen=True)
class StreamConfig:
    name: str
    estimator: str
    sequence: bool
    verify_all: bool = False


CONFIGS = (
    StreamConfig("single, ransac", "ransac", False),
    StreamConfig("single, usac", "usac_accurate", False),
    StreamConfig("sequence, ransac, verify all", "ransac", True, verify_all=True),
    StreamConfig("sequence, usac, verify all", "usac_accurate", True, verify_all=True),
    StreamConfig("sequence, usac (default)", "usac_accurate", True),
)


@dataclass
class Run:
    seconds: float = 0.0
    frames: int = 0
    timings: list[dict] = field(default_factory=list)
    verified: list[int] = field(default_factory=list)


def stream_chunk(store: MapStore, config: StreamConfig, frames: list, tracker_state: dict, run: Run) -> None:
    """Localize one chunk of the stream; the tracker (the filter's belief) carries over between chunks."""
    key = config.name
    if key not in tracker_state:
        localizer = Localizer(store, QuerySettings(estimator=config.estimator))
        settings = SequenceSettings(verify_reach=None) if config.verify_all else SequenceSettings()
        tracker = TrajectoryTracker(localizer, settings, reset_gap_s=1e9) if config.sequence else None
        list(answer_stream(localizer, frames[:1]))  # warm-up: lazy initialisation in the runtimes
        tracker_state[key] = (localizer, tracker)
    localizer, tracker = tracker_state[key]
    start = time.perf_counter()
    for answer in answer_stream(localizer, frames, tracker=tracker):
        if answer.result is not None:
            run.timings.append(answer.result.timings_ms)
            run.verified.append(len(answer.result.candidates))
    run.seconds += time.perf_counter() - start
    run.frames += len(frames)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("map")
    ap.add_argument("queries")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=20, help="frames each configuration runs before the next")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()

    frames = list(open_source(args.queries))[: args.frames]
    runs = {c.name: Run() for c in CONFIGS}
    state: dict = {}
    with MapStore.open(args.map, readonly=True) as store, store.hold():
        try:
            for lo in range(0, len(frames), args.chunk):
                for config in CONFIGS:
                    stream_chunk(store, config, frames[lo : lo + args.chunk], state, runs[config.name])
        finally:
            for localizer, _ in state.values():
                localizer.close()
    rows = []
    for config in CONFIGS:
        run = runs[config.name]
        medians = {s: float(np.median([t[s] for t in run.timings])) for s in STAGES}
        rows.append(
            {
                "config": config.name,
                "frames": run.frames,
                "fps": run.frames / run.seconds,
                "median_ms": medians,
                "verified": float(np.mean(run.verified)),
            }
        )
    print(f"{args.map} <- {args.queries}, {len(frames)} frames, load {machine()['load_avg']}")
    header = " ".join(f"{s:>8s}" for s in STAGES)
    print(f"{'config':32s} {'fps':>6s} {'verified':>8s} {header}")
    for r in rows:
        stages = " ".join(f"{r['median_ms'][s]:8.1f}" for s in STAGES)
        print(f"{r['config']:32s} {r['fps']:6.2f} {r['verified']:8.1f} {stages}")
    write_json({"machine": machine(), "map": args.map, "rows": rows}, args.out)


if __name__ == "__main__":
    main()
