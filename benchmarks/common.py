"""What the benchmarks share: the machine's description, targets as figures, JSON output, the data paths."""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

from tests.datapaths import GARDENS, REPO

CACHE = REPO / "artifacts" / "bench_cache"


def machine() -> dict:
    load = os.getloadavg()
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "load_avg": [round(v, 2) for v in load],
    }


def target(name: str, value: float, limit: float, unit: str, higher_is_better: bool = False) -> dict:
    """One judged figure: its value, the limit, value / limit and whether it meets it."""
    ratio = value / limit if limit else float("nan")
    met = value >= limit if higher_is_better else value <= limit
    return {
        "name": name,
        "value": round(float(value), 4),
        "target": limit,
        "unit": unit,
        "ratio": round(float(ratio), 4),
        "met": bool(met),
        "rule": ">=" if higher_is_better else "<=",
    }


def print_targets(targets: list[dict]) -> None:
    print(f"{'figure':52s} {'value':>11s} {'target':>12s} {'ratio':>7s}  met")
    for t in targets:
        print(
            f"{t['name']:52s} {t['value']:11.3f} {t['rule']}{t['target']:>10} {t['ratio']:7.3f}  "
            f"{'yes' if t['met'] else 'NO'}  {t['unit']}"
        )


def parser(doc: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--out", type=Path, help="write the figures as JSON here")
    p.add_argument("--quick", action="store_true", help="small sizes: a smoke run")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    return p


def map_parser(doc: str) -> argparse.ArgumentParser:
    """The arguments of the benchmarks run by hand on a built map: MAP QUERY_FOLDER --gt GT.csv."""
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("map")
    p.add_argument("queries")
    p.add_argument("--gt", required=True)
    p.add_argument("--tolerance", type=float, default=2)
    p.add_argument("--out", type=Path)
    return p


def write_json(result: dict, out: Path | None) -> None:
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2, default=float) + "\n")


def gardens_available() -> bool:
    return (GARDENS / "day_right").is_dir() and (GARDENS / "query").is_dir()
