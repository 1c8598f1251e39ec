"""`vprdb query` speed, the defaults beside the alternatives: frames/s and per-stage medians per frame.

    python -m benchmarks.bench_stream [MAP QUERY_FOLDER] [--frames 200] [--quick] [--out FILE.json]

Without MAP and QUERY_FOLDER: bench_pipeline's cached GardensPoint day_right map (built on first use)
and its night_right frames, or the synthetic street without the real data. Each configuration streams
the same frames through `answer_stream` (what `vprdb query` runs), after one warm-up frame, in
alternation with the others so that a busy machine slows them alike: single frame and `--sequence`,
with the default verifier and with the paper's RANSAC, verifying all candidates or only some: a single
frame stops at a decisive candidate, a `--sequence` frame verifies those a trusted track finds
plausible. Rates are frames over wall time; "verified" is the mean number of candidates matched per
frame. The default rows are judged against the real-time targets.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vprdb.config import QuerySettings, SequenceSettings
from vprdb.models.matchers import DEFAULT_ESTIMATOR
from vprdb.pipeline import Localizer, TrajectoryTracker, answer_stream
from vprdb.sources import open_source
from vprdb.store import MapStore

from .bench_pipeline import dataset, reference_map
from .common import machine, print_targets, target, write_json

STAGES = ("decode", "global", "local", "retrieve", "track", "load", "match", "score", "total")


@dataclass(frozen=True)
class StreamConfig:
    estimator: str
    sequence: bool
    verify_all: bool = False

    @property
    def default(self) -> bool:
        """What `vprdb query` (with or without --sequence) runs when given no tuning flag."""
        return self.estimator == DEFAULT_ESTIMATOR and not self.verify_all

    @property
    def name(self) -> str:
        words = ["sequence" if self.sequence else "single", self.estimator]
        if self.verify_all:
            words.append("verify all")
        return ", ".join(words) + (" (default)" if self.default else "")


CONFIGS = tuple(
    dict.fromkeys(
        (
            StreamConfig(DEFAULT_ESTIMATOR, False),
            StreamConfig(DEFAULT_ESTIMATOR, False, verify_all=True),
            StreamConfig("ransac", False),
            StreamConfig(DEFAULT_ESTIMATOR, True),
            StreamConfig(DEFAULT_ESTIMATOR, True, verify_all=True),
            StreamConfig("ransac", True),
        )
    )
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
        stop = None if config.verify_all else QuerySettings.decisive_z
        localizer = Localizer(store, QuerySettings(estimator=config.estimator, decisive_z=stop))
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
    ap.add_argument("map", nargs="?", help="default: bench_pipeline's cached map")
    ap.add_argument("queries", nargs="?", help="default: that map's query frames")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=20, help="frames each configuration runs before the next")
    ap.add_argument("--quick", action="store_true", help="20 frames: a smoke run")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    if (args.map is None) != (args.queries is None):
        ap.error("give both MAP and QUERY_FOLDER, or neither")
    if args.map is None:
        data = dataset(args.quick)
        args.map, args.queries = str(reference_map(data)[0]), str(data["query"])
    if args.quick:
        args.frames, args.chunk = min(args.frames, 20), min(args.chunk, 10)

    frames = list(open_source(args.queries))[: args.frames]
    runs = {c.name: Run() for c in CONFIGS}
    state: dict = {}
    with MapStore.open(args.map, readonly=True) as store:  # each read opens the map, as `vprdb query` does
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
    print(f"{'config':38s} {'fps':>6s} {'verified':>8s} {header}")
    for r in rows:
        stages = " ".join(f"{r['median_ms'][s]:8.1f}" for s in STAGES)
        print(f"{r['config']:38s} {r['fps']:6.2f} {r['verified']:8.1f} {stages}")
    by_name = {r["config"]: r for r in rows}
    single = by_name[StreamConfig(DEFAULT_ESTIMATOR, False).name]
    sequence = by_name[StreamConfig(DEFAULT_ESTIMATOR, True).name]
    targets = [
        target("query --sequence, default: frames/s", sequence["fps"], 10.0, "fps", higher_is_better=True),
        target("query --sequence, default: median ms a frame", sequence["median_ms"]["total"], 100.0, "ms"),
        target("query, default single frame: frames/s", single["fps"], 6.0, "fps", higher_is_better=True),
    ]
    print()
    print_targets(targets)
    write_json({"machine": machine(), "map": args.map, "rows": rows, "targets": targets}, args.out)


if __name__ == "__main__":
    main()
