"""Every benchmark in one run (`make bench`): each module's table, then every judged figure, one JSON file.

    python -m benchmarks.run_all [--out artifacts/bench.json] [--quick] [--only a,b] [--threads 2]

Each `benchmarks/bench_*.py` runs as its own subprocess (a fresh process: no warm caches, no memory carried
from one to the next, a crash stays one module's error), writing its figures to a temporary JSON file.
bench_utility runs inside bench_pipeline (its part (e)) and is not run twice; bench_ransac and
bench_sequence_gp take a map and a query folder and are run by hand. --quick asks each module for
a smoke run (small sizes), a minute or two in all when the machine is idle.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .common import REPO, machine, print_targets

HERE = Path(__file__).resolve().parent
# Runs first (bench_storage measures the map bench_pipeline builds) and inside another module.
ORDER = ("bench_pipeline", "bench_storage", "bench_retrieval")
INSIDE = {"bench_utility": "bench_pipeline"}
# Run by hand on a map you built (their docstrings give the command): ~10 min each on GardensPoint.
NEEDS_A_MAP = ("bench_ransac", "bench_sequence_gp")
# Smoke-run arguments of modules that have no --quick of their own.
QUICK_ARGS = {
    "bench_models": ["--repeats", "1", "--models", "effnet-lite0-vlad,xfeat,mnn-ransac"],
    "bench_sequence": ["--sizes", "1000", "10000", "--frames", "50"],
}


def modules(only: list[str] | None) -> list[str]:
    found = sorted(p.stem for p in HERE.glob("bench_*.py"))
    ordered = [m for m in ORDER if m in found] + [m for m in found if m not in ORDER]
    return [m for m in ordered if m not in INSIDE and m not in NEEDS_A_MAP and (not only or m in only)]


def command(name: str, out: Path, quick: bool, threads: int) -> list[str]:
    text = (HERE / f"{name}.py").read_text()
    cmd = [sys.executable, "-m", f"benchmarks.{name}"]
    if "--out" in text:
        cmd += ["--out", str(out)]
    if "--threads" in text:
        cmd += ["--threads", str(threads)]
    if quick:
        cmd += QUICK_ARGS.get(name, ["--quick"] if "--quick" in text else [])
    return cmd


def derived_targets(name: str, result: dict) -> list[dict]:
    """Each module's judged figures: its own "targets" list, if it gives one."""
    return [{"benchmark": name, **t} for t in result.get("targets", []) if isinstance(t, dict)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=REPO / "artifacts" / "bench.json")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--only", help="comma-separated module names (default: every benchmarks/bench_*.py)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    only = [m.strip() for m in args.only.split(",")] if args.only else None
    report = {
        "machine": machine(),
        "quick": args.quick,
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        "benchmarks": {},
        "targets": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        for name in modules(only):
            out = Path(tmp) / f"{name}.json"
            print(f"\n=== {name} ===", flush=True)
            start = time.perf_counter()
            proc = subprocess.run(command(name, out, args.quick, args.threads), cwd=REPO)
            seconds = time.perf_counter() - start
            entry: dict = {"seconds": round(seconds, 1), "returncode": proc.returncode}
            if out.is_file():
                entry["result"] = json.loads(out.read_text())
                report["targets"] += derived_targets(name, entry["result"])
            report["benchmarks"][name] = entry
    report["machine_after"] = machine()
    print("\n=== judged figures ===")
    print_targets(report["targets"])
    failed = [n for n, e in report["benchmarks"].items() if e["returncode"] != 0]
    if failed:
        print(f"failed: {', '.join(failed)}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2, default=float) + "\n")
    print(f"figures written to {args.out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
