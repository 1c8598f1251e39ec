"""Which homography estimator verifies candidates: time per candidate and the decisions it leads to.

The mutual-NN matches of every (query, candidate) pair are computed once; each estimator then verifies
the same matches, so the rows differ only in the estimator. Recall@1 after reranking and the share of
queries whose best place changes against cv2.RANSAC are what decide.

    python -m benchmarks.bench_ransac MAP QUERY_FOLDER --gt GT.csv [--tolerance 2] [--every 1] [--out F.json]
"""

from __future__ import annotations

import json
import time

import numpy as np

from vprdb.config import QuerySettings
from vprdb.evaluate import Correctness, load_ground_truth
from vprdb.models.matchers import ESTIMATORS, mutual_nearest_neighbours, ransac_inliers
from vprdb.pipeline import Localizer, prepare_frame
from vprdb.sources import open_source
from vprdb.store import MapStore

from .common import map_parser

METHODS = tuple(ESTIMATORS)


def inliers(p0: np.ndarray, p1: np.ndarray, method: str) -> int:
    return int(ransac_inliers(p0, p1, estimator=method).sum())


def main() -> None:
    ap = map_parser(__doc__)
    ap.add_argument("--every", type=int, default=1)
    args = ap.parse_args()

    store = MapStore.open(args.map, readonly=True)
    gt = load_ground_truth(args.gt)
    judge = Correctness(store, gt, args.tolerance, None)
    loc = Localizer(store, QuerySettings(mode="vanilla", threads=1))
    seconds = dict.fromkeys(METHODS, 0.0)
    correct = {m: [] for m in METHODS}
    best = {m: [] for m in METHODS}
    pairs = 0
    for frame in open_source(args.queries, every=args.every):
        target = gt.target(frame.name)
        if target is None:
            continue
        image, _ = prepare_frame(frame, store.settings)
        description, q, _ = loc.observe(image)
        ids, _ = loc.shortlist(description)
        refs = store.keypoints([int(i) for i in ids])
        pairs_of_query = []
        for pid in ids:
            r = refs[int(pid)][0]
            mm = mutual_nearest_neighbours(q.descriptors, r.descriptors)
            pairs_of_query.append(
                (
                    np.ascontiguousarray(q.keypoints[mm[:, 0]], np.float32),
                    np.ascontiguousarray(r.keypoints[mm[:, 1]], np.float32),
                    len(q) + len(r),
                )
            )
        for m in METHODS:
            scores = []
            for p0, p1, total in pairs_of_query:
                t0 = time.perf_counter()
                n = inliers(p0, p1, m)
                seconds[m] += time.perf_counter() - t0
                scores.append(n / total)
            top = int(ids[int(np.argmax(scores))])
            best[m].append(top)
            correct[m].append(bool(judge.flags(target, [top])[0]))
        pairs += len(ids)
    loc.close()
    rows = []
    for m in METHODS:
        changed = float(np.mean(np.array(best[m]) != np.array(best["ransac"])))
        rows.append(
            {
                "method": m,
                "recall@1": float(np.mean(correct[m])),
                "ms_per_candidate": 1e3 * seconds[m] / max(pairs, 1),
                "best_changed_vs_ransac": changed,
            }
        )
    print(f"{len(correct['ransac'])} queries, {pairs} (query, candidate) pairs")
    print(f"{'method':15s} {'R@1':>6s} {'ms/cand':>8s} {'best changed':>12s}")
    for r in rows:
        print(
            f"{r['method']:15s} {100 * r['recall@1']:6.1f} {r['ms_per_candidate']:8.2f} "
            f"{100 * r['best_changed_vs_ransac']:11.1f}%"
        )
    if args.out:
        args.out.write_text(json.dumps({"map": args.map, "queries": args.queries, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
