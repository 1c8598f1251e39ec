"""The fuzzing harness on a long budget (`make fuzz`): hostile input against `vprdb`, each run a process.

    python -m benchmarks.fuzz [--minutes 10] [--seed 0] [--kind all|numbers|damaged|sources|gt|live|
                               eval-outputs|interrupt|pipe|images|csv] [--cases N] [--out FILE.json]

Round after round, one case of each kind: hostile option values, damaged map files read by every command
that reads maps, hostile file names, image bytes, manifests, stdin lines and symlinks ingested and
queried, hostile ground truths, eval output options (report folders, traverses, files to keep), cameras
and stream URLs that are not there, a Ctrl-C at a random moment of an ingest, a reader of stdout that
goes away. Every run is held to the rules of tests/fuzzing.py (exit code 0/1/2/130, one closing error
line, no traceback, no other library's log lines, no run past its bound, committed places intact and
the utility equal to a batch recompute after every write).
Prints each finding with the seed that replays it, then how many runs of each kind were made; exits 1
when there is a finding.
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from fuzzing import (  # noqa: E402
    CASE_KINDS,
    Case,
    World,
    check_case,
    csv_findings,
    image_findings,
    map_state_problems,
    output_problems,
    run_process,
    snapshot,
)
from mapcheck import SMALL, write_traverses  # noqa: E402

from vprdb.sources import open_source  # noqa: E402
from vprdb.store import MapStore  # noqa: E402


def interrupt_case(rng: random.Random, world: World, i: int) -> list[str]:
    """Ctrl-C at a random moment of an ingest: exit 130 (or done first), the map whole and intact."""
    target = world.fresh_map(f"i{i}.vprdb")
    before = snapshot(str(target))
    argv = ["ingest", str(target), str(world.route), "--traverse", f"night{i}", "--frame-positions"]
    run = run_process(argv, interrupt_s=rng.uniform(0.5, 8.0))
    problems = output_problems(run, 120) + map_state_problems(str(target), before)
    if run.code not in (0, 130, -signal.SIGINT):
        problems.append(f"exit {run.code} after Ctrl-C")
    return [f"interrupt: {p} [vprdb {' '.join(argv)}]" for p in problems]


def pipe_case(rng: random.Random, world: World, i: int) -> list[str]:
    """`vprdb query MAP FRAMES | head -1`: the reader goes away; a quiet end, no traceback."""
    argv = [sys.executable, "-m", "vprdb", "query", str(world.good_map), str(world.route)]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO)
    start = time.perf_counter()
    proc.stdout.readline()
    proc.stdout.close()
    try:
        _, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        return ["pipe: the query did not end after its reader went away"]
    text = err.decode("utf-8", "replace")
    problems = []
    if proc.returncode not in (0, 1):
        problems.append(f"exit {proc.returncode}")
    if "Traceback" in text or "Exception ignored" in text or "BrokenPipe" in text:
        problems.append("a traceback or a broken-pipe message: " + text.strip().splitlines()[-1][:200])
    if time.perf_counter() - start > 120:
        problems.append("too slow")
    return [f"pipe: {p}" for p in problems]


def run_kind(kind: str, rng: random.Random, world: World, i: int) -> tuple[int, list[str]]:
    """(runs made, findings) of one case of `kind`."""
    if kind == "images":
        return 50, [p for _ in range(50) for p in image_findings(rng)]
    if kind == "csv":
        return 40, [p for _ in range(20) for p in csv_findings(rng, world)]
    if kind == "interrupt":
        return 1, interrupt_case(rng, world, i)
    if kind == "pipe":
        return 1, pipe_case(rng, world, i)
    make = CASE_KINDS[kind]
    cases = make(rng, world, i)
    cases = cases if isinstance(cases, list) else [cases]
    found = []
    for case in cases:
        assert isinstance(case, Case)
        found += check_case(case, run_process)
    return len(cases), found


KINDS = ("numbers", "damaged", "sources", "gt", "live", "eval-outputs", "interrupt", "pipe", "images", "csv")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--seed", type=int, default=0, help="the first case's seed; each next case adds 1")
    p.add_argument("--kind", default="all", choices=("all", *KINDS))
    p.add_argument("--cases", type=int, default=0, help="stop after this many cases (0: when time is up)")
    p.add_argument("--out", type=Path)
    args = p.parse_args()
    kinds = KINDS if args.kind == "all" else (args.kind,)
    deadline = time.monotonic() + 60 * args.minutes
    runs = dict.fromkeys(kinds, 0)
    findings: list[str] = []
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        from vprdb.pipeline import Ingestor

        root = Path(tmp)
        route = Path(write_traverses(root, ["day"], frames=4)["day"])
        good = root / "good.vprdb"
        with MapStore.create(good, SMALL) as store:
            Ingestor(store).run(open_source(str(route)), "day")
        world = World(root, good, route, sorted(route.glob("*.jpg")))
        seed, done = args.seed, 0
        while time.monotonic() < deadline and (not args.cases or done < args.cases):
            kind = kinds[done % len(kinds)]
            made, found = run_kind(kind, random.Random(seed), world, seed)
            runs[kind] += made
            for f in found:
                print(f"FINDING seed {seed} ({kind}): {f}", flush=True)
            findings += [f"seed {seed} ({kind}): {f}" for f in found]
            seed += 1
            done += 1
    seconds = time.perf_counter() - started
    print(f"{sum(runs.values())} runs in {seconds / 60:.1f} min ({done} cases from seed {args.seed}):")
    for kind, n in runs.items():
        print(f"  {kind:10s} {n:5d} runs")
    print(f"{len(findings)} findings")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        result = {"benchmark": "fuzz", "seed": args.seed, "cases": done, "runs": runs, "findings": findings}
        args.out.write_text(json.dumps({**result, "seconds": round(seconds, 1)}, indent=2) + "\n")
    sys.exit(1 if findings else 0)


if __name__ == "__main__":
    signal.signal(signal.SIGINT, signal.default_int_handler)
    main()
