"""Sequence filtering on a real query stream: forward, reversed, and with every 2nd frame dropped.

Per-frame shortlists and scores do not depend on the stream's order, so the queries are matched once
(`vprdb.evaluate.evaluate`) and the causal filter then runs over the same traces in the three orders.

    python -m benchmarks.bench_sequence_gp MAP QUERY_FOLDER --gt GT.csv [--estimator usac_accurate]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from vprdb.config import SequenceSettings
from vprdb.evaluate import Correctness, evaluate, filter_traces, load_ground_truth
from vprdb.pipeline import UtilityView
from vprdb.sources import open_source
from vprdb.store import MapStore


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("map")
    ap.add_argument("queries")
    ap.add_argument("--gt", required=True)
    ap.add_argument("--tolerance", type=float, default=2)
    ap.add_argument("--modes", default="vanilla,es+ps")
    ap.add_argument("--estimator", default=None)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()

    store = MapStore.open(args.map, readonly=True)
    gt = load_ground_truth(args.gt)
    modes = tuple(args.modes.split(","))
    report = evaluate(
        store, open_source(args.queries), gt, tolerance=args.tolerance, modes=modes, estimator=args.estimator
    )
    view = UtilityView.from_store(store)
    judge = Correctness(store, gt, args.tolerance, None)
    rows = []
    for mode in modes:
        traces = report.traces[(store.settings.matcher, mode, None)]
        for stream, order in (("forward", traces), ("reversed", traces[::-1]), ("every 2nd", traces[::2])):
            single = np.mean([judge.flags(gt.target(t.name), t.place_ids[:1])[0] for t in order])
            answers = filter_traces(view, order, SequenceSettings())
            filtered = np.mean(
                [judge.flags(gt.target(t.name), a[:1])[0] for t, a in zip(order, answers, strict=True)]
            )
            rows.append(
                {
                    "mode": mode,
                    "stream": stream,
                    "frames": len(order),
                    "single_r1": float(single),
                    "sequence_r1": float(filtered),
                }
            )
    print(f"{args.map} <- {args.queries} ({report.queries} queries, estimator {args.estimator or 'ransac'})")
    print(f"{'mode':8s} {'stream':10s} {'frames':>6s} {'single R@1':>10s} {'sequence R@1':>12s}")
    for r in rows:
        print(
            f"{r['mode']:8s} {r['stream']:10s} {r['frames']:6d} {100 * r['single_r1']:10.1f} "
            f"{100 * r['sequence_r1']:12.1f}"
        )
    if args.out:
        args.out.write_text(json.dumps({"map": args.map, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
