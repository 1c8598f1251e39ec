"""Sequence filtering on a real query stream: forward, reversed, and with every 2nd frame dropped,
verifying every candidate and (the default) only those a trusted track finds plausible.

Per-frame shortlists and scores do not depend on the stream's order, so the queries are matched once
(`vprdb.evaluate.evaluate`) and the causal filter then runs over the same traces in the three orders.

    python -m benchmarks.bench_sequence_gp MAP QUERY_FOLDER --gt GT.csv [--estimator usac_accurate]
        [--sweep-x 5,6,7]   # also ES+PS (and PS, if in --modes) at these top-X values
"""

from __future__ import annotations

import json

import numpy as np

from vprdb import scoring
from vprdb.config import SequenceSettings
from vprdb.evaluate import Correctness, evaluate, filter_traces, load_ground_truth
from vprdb.sources import open_source
from vprdb.store import MapStore

from .common import map_parser


def main() -> None:
    ap = map_parser(__doc__)
    ap.add_argument("--modes", default="vanilla,es+ps")
    ap.add_argument("--estimator", default=None)
    ap.add_argument("--sweep-x", default="", help="comma-separated top-X values")
    args = ap.parse_args()

    store = MapStore.open(args.map, readonly=True)
    gt = load_ground_truth(args.gt)
    modes = tuple(args.modes.split(","))
    sweep = tuple(int(x) for x in args.sweep_x.split(",") if x)
    report = evaluate(
        store,
        open_source(args.queries),
        gt,
        tolerance=args.tolerance,
        modes=modes,
        estimator=args.estimator,
        sweep=sweep,
    )
    view = store.utility_view()
    stored = store.calibration()
    calibration = scoring.Calibration.from_dict(stored) if stored else scoring.NEUTRAL
    judge = Correctness(store, gt, args.tolerance, None)
    rows = []
    rows_by = {
        (r.mode, r.top_x): r for r in report.rows + report.sweep if r.mode != "global" and not r.sequence
    }
    pruned, verify_all = SequenceSettings(), SequenceSettings(verify_reach=None)
    for (_, mode, top_x), traces in report.traces.items():
        if mode == "global":
            continue
        for stream, order in (("forward", traces), ("reversed", traces[::-1]), ("every 2nd", traces[::2])):
            single = np.mean([judge.flags(gt.target(t.name), t.place_ids[:1])[0] for t in order])
            filtered = {}
            for name, settings in (("all", verify_all), ("pruned", pruned)):
                answers, _ = filter_traces(view, order, settings, calibration)
                filtered[name] = np.mean(
                    [judge.flags(gt.target(t.name), a[:1])[0] for t, a in zip(order, answers, strict=True)]
                )
            rows.append(
                {
                    "mode": mode,
                    "top_x": top_x,
                    "storage": rows_by[(mode, top_x)].storage,
                    "time": rows_by[(mode, top_x)].time,
                    "stream": stream,
                    "frames": len(order),
                    "single_r1": float(single),
                    "sequence_r1_verify_all": float(filtered["all"]),
                    "sequence_r1": float(filtered["pruned"]),
                }
            )
    print(f"{args.map} <- {args.queries} ({report.queries} queries, estimator {args.estimator or 'ransac'})")
    print(
        f"{'mode':12s} {'storage':>7s} {'time':>5s} {'stream':10s} {'frames':>6s} single R@1  "
        "seq R@1 (verify all)  seq R@1 (default)"
    )
    for r in rows:
        mode = r["mode"] + ("" if r["top_x"] is None else f" X={r['top_x']}")
        figures = f"{r['storage']:7.2f} {r['time']:5.2f} {r['stream']:10s} {r['frames']:6d}"
        print(
            f"{mode:12s} {figures} {100 * r['single_r1']:10.1f} {100 * r['sequence_r1_verify_all']:21.1f} "
            f"{100 * r['sequence_r1']:18.1f}"
        )
    print("the eval table's rows (+seq: the default pruning, forward stream), and when to trust them")
    for r in report.rows + report.sweep:
        d = r.as_dict()
        name = r.mode + ("" if r.top_x is None else f" X={r.top_x}") + (" +seq" if r.sequence else "")
        trust = "-" if r.pr is None else f"AUC {100 * d['pr_auc']:.1f} R@100%P {100 * d['recall@100p']:.1f}"
        print(
            f"  {name:16s} R@1 {100 * r.recall[1]:5.1f} storage {r.storage:.2f}  {trust}  "
            f"99%P at {d.get('threshold@99p')}"
        )
    confidences = {
        f"{mode} X={top_x}": [
            {"query": t.name, "confidence": t.confidence, "correct": bool(c[:1].any())}
            for t, c in zip(traces, report.correct[key], strict=True)
        ]
        for key, traces in report.traces.items()
        for _, mode, top_x in [key]
        if mode != "global"
    }
    if args.out:
        table = [r.as_dict() for r in report.rows + report.sweep]
        args.out.write_text(
            json.dumps({"map": args.map, "rows": rows, "table": table, "confidences": confidences}, indent=2)
        )


if __name__ == "__main__":
    main()
