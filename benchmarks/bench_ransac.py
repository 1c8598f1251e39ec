"""Which geometric verifier checks candidates: its time and the answers it leads to, as `vprdb eval`.

The mutual-NN matches of every (query, candidate) pair are computed once per selection mode; each
variant then verifies the same matches, and its inliers go through the query's own ranking (the fused
score with the map's stored calibration, `Localizer.rank`) and the sequence filter of `eval --sequence`
(`filter_traces`, default settings). Rows differ only in the verification. Times are single-thread
seconds inside the verification calls, the variants interleaved query by query.

A variant is NAME[:key=value...]: NAME an estimator of `--estimator` or an OpenCV method (ransac, rho,
usac_accurate, usac_prosac, ...); keys: iters (maxIters), conf (confidence), thr (px), model (homography
or fundamental), pre (candidates with fewer mutual-NN matches get 0 inliers unverified), sort (1: matches
by descending descriptor similarity first, what PROSAC-style samplers expect), refine (the K candidates
with most inliers are verified again by the paper's RANSAC, its inliers kept), escalate (a candidate
with at least N inliers is verified again by the paper's RANSAC), shuffle (the matches in a seeded
random order: the same estimator with other random samples, what says how much of a difference is the
estimator's own luck).

    python -m benchmarks.bench_ransac MAP QUERY_FOLDER --gt GT.csv [--tolerance 2] [--every 1]
        [--variants ransac,usac_accurate,ransac:iters=500] [--modes vanilla,es+ps] [--pairs F.pkl]
        [--own-calibration] [--out F.json]
"""

from __future__ import annotations

import dataclasses
import pickle
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from vprdb import scoring
from vprdb.config import QuerySettings, SequenceSettings
from vprdb.evaluate import Correctness, load_ground_truth
from vprdb.evaluate.collect import QueryTrace, ranked_as_queried
from vprdb.evaluate.table import SequenceRows
from vprdb.models.matchers import (
    ESTIMATORS,
    GeometricVerifier,
    model_inliers,
    mutual_nearest_neighbours,
    normalized,
)
from vprdb.pipeline import Localizer, measure_calibration, prepare_frame
from vprdb.pipeline.query import Candidate
from vprdb.sources import open_source
from vprdb.store import MapStore
from vprdb.types import LocalFeatures, MatchResult
from vprdb.utility import keypoint_mask

from .common import map_parser, write_json

PAPER = ESTIMATORS["ransac"]


@dataclass(frozen=True)
class Variant:
    name: str
    spec: GeometricVerifier
    pre: int = 0
    sort: bool = False
    refine: int = 0
    escalate: int = 0
    shuffle: int = 0


def parse_variant(text: str) -> Variant:
    name, *options = text.split(":")
    spec = ESTIMATORS[name] if name in ESTIMATORS else GeometricVerifier(getattr(cv2, name.upper()))
    kw: dict = {}
    for option in options:
        key, value = option.split("=")
        if key == "iters":
            spec = dataclasses.replace(spec, max_iters=int(value))
        elif key == "conf":
            spec = dataclasses.replace(spec, confidence=float(value))
        elif key == "thr":
            spec = dataclasses.replace(spec, threshold=float(value))
        elif key == "model":
            spec = dataclasses.replace(spec, model=value)
        elif key in ("pre", "refine", "escalate", "shuffle"):
            kw[key] = int(value)
        elif key == "sort":
            kw["sort"] = bool(int(value))
        else:
            raise SystemExit(f"unknown variant key {key!r} in {text!r}")
    return Variant(text, spec, **kw)


@dataclass
class Pair:
    p0: np.ndarray  # (M, 2) f32 query keypoints of the mutual-NN matches
    p1: np.ndarray  # (M, 2) f32 candidate keypoints
    similarity: np.ndarray  # (M,) descriptor dot products
    n_ref: int  # kept candidate keypoints


@dataclass
class Query:
    name: str
    ids: np.ndarray
    dists: np.ndarray
    n_query: int
    pairs: dict[str, list[Pair]] = field(default_factory=dict)  # mode -> one per candidate


def collect_pairs(store: MapStore, loc: Localizer, args, modes: list[str]) -> list[Query]:
    gt = load_ground_truth(args.gt)
    view = loc.view
    kept = {m: view.kept_masks(m) for m in modes}
    out = []
    for frame in open_source(args.queries, every=args.every):
        if gt.target(frame.name) is None:
            continue
        image, _ = prepare_frame(frame, store.settings)
        description, q, _ = loc.observe(image)
        ids, dists = loc.shortlist(description)
        refs = store.keypoints([int(i) for i in ids], None)
        query = Query(frame.name, np.asarray(ids), np.asarray(dists), len(q))
        qd = normalized(q.descriptors)
        for m in modes:
            query.pairs[m] = []
            for pid in ids:
                feats, clusters = refs[int(pid)]
                r = feats.subset(keypoint_mask(kept[m][view.row[int(pid)]], clusters))
                mm = mutual_nearest_neighbours(q.descriptors, r.descriptors)
                sim = (qd[mm[:, 0]] * normalized(r.descriptors)[mm[:, 1]]).sum(axis=1)
                query.pairs[m].append(
                    Pair(
                        np.ascontiguousarray(q.keypoints[mm[:, 0]], np.float32),
                        np.ascontiguousarray(r.keypoints[mm[:, 1]], np.float32),
                        sim.astype(np.float32),
                        len(r),
                    )
                )
        out.append(query)
    return out


def verify(pairs: list[Pair], v: Variant) -> tuple[np.ndarray, float]:
    """(C,) inliers of one shortlist under a variant, and the seconds it took."""
    t0 = time.perf_counter()
    counts = np.zeros(len(pairs), np.int64)
    for i, pair in enumerate(pairs):
        if len(pair.p0) < max(v.pre, 1):
            continue
        p0, p1 = pair.p0, pair.p1
        if v.sort:
            order = np.argsort(-pair.similarity, kind="stable")
            p0, p1 = p0[order], p1[order]
        if v.shuffle:
            order = np.random.default_rng(v.shuffle).permutation(len(p0))
            p0, p1 = p0[order], p1[order]
        counts[i] = model_inliers(p0, p1, v.spec).sum()
        if v.escalate and counts[i] >= v.escalate:
            counts[i] = model_inliers(pair.p0, pair.p1, PAPER).sum()
    if v.refine:
        for i in np.argsort(-counts, kind="stable")[: v.refine]:
            counts[i] = model_inliers(pairs[i].p0, pairs[i].p1, PAPER).sum()
    return counts, time.perf_counter() - t0


class VariantMatcher:
    """mnn-ransac with a variant's verification, for measuring the calibration a map would get."""

    def __init__(self, v: Variant) -> None:
        self.v = v

    def match(self, q: LocalFeatures, r: LocalFeatures, image_size=None) -> MatchResult:
        mm = mutual_nearest_neighbours(q.descriptors, r.descriptors)
        sim = (normalized(q.descriptors)[mm[:, 0]] * normalized(r.descriptors)[mm[:, 1]]).sum(axis=1)
        pair = Pair(q.keypoints[mm[:, 0]], r.keypoints[mm[:, 1]], sim, len(r))
        counts, _ = verify([pair], self.v)
        inliers = np.arange(len(mm)) < counts[0]  # the calibration reads only the count
        return MatchResult(mm, inliers)


def ranked_trace(loc: Localizer, query: Query, pairs: list[Pair], inliers: np.ndarray) -> QueryTrace:
    """What `vprdb eval` records for one query: the ranked shortlist (as `evaluate.collect` builds it)."""
    paper = scoring.paper_score(inliers, query.n_query, np.array([p.n_ref for p in pairs]))
    candidates = [
        Candidate(int(i), float(d), float(s), int(k), int(p.n_ref), float(s))
        for i, d, s, k, p in zip(query.ids, query.dists, paper, inliers, pairs, strict=True)
    ]
    ranked, verified = ranked_as_queried(loc, candidates)
    return QueryTrace(
        query.name,
        np.array([c.place_id for c in ranked]),
        np.array([c.paper_score for c in ranked]),
        np.array([c.score for c in ranked]),
        loc.confidence(ranked[:verified]),
        np.array([c.inliers for c in ranked]),
        np.array([c.global_distance for c in ranked]),
        np.array([c.kept_keypoints for c in ranked]),
        verified,
    )


def recall1(
    loc: Localizer, judge: Correctness, gt, queries: list[Query], mode: str, inliers: list[np.ndarray]
) -> tuple[float, float, list[int]]:
    """(single-frame R@1, --sequence R@1, top-1 place per query) under the localizer's calibration."""
    traces = [ranked_trace(loc, q, q.pairs[mode], k) for q, k in zip(queries, inliers, strict=True)]
    single = np.mean([judge.flags(gt.target(t.name), t.place_ids[:1])[0] for t in traces])
    aligned = loc.store.settings.aligned_traverses
    rows = SequenceRows(loc.view, judge, SequenceSettings(), loc.calibration, aligned)
    recall, _ = rows.score(traces)
    return float(single), float(recall[1]), [int(t.place_ids[0]) for t in traces]


def main() -> None:
    ap = map_parser(__doc__)
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--modes", default="vanilla,es+ps")
    ap.add_argument("--variants", default=",".join(ESTIMATORS))
    ap.add_argument("--pairs", help="pickle of the mutual-NN matches: written if absent, read if present")
    ap.add_argument(
        "--own-calibration", action="store_true", help="also rank under each variant's own calibration"
    )
    args = ap.parse_args()
    modes = args.modes.split(",")
    variants = [parse_variant(t) for t in args.variants.split(",")]

    store = MapStore.open(args.map, readonly=True)
    gt = load_ground_truth(args.gt)
    judge = Correctness(store, gt, args.tolerance, None)
    loc = Localizer(store, QuerySettings(mode="vanilla", threads=1))
    queries = None
    if args.pairs:
        try:
            with open(args.pairs, "rb") as f:
                queries = pickle.load(f)
        except FileNotFoundError:
            pass
    if queries is None:
        queries = collect_pairs(store, loc, args, modes)
        if args.pairs:
            with open(args.pairs, "wb") as f:
                pickle.dump(queries, f)
    inliers = {(v.name, m): [] for v in variants for m in modes}
    seconds = dict.fromkeys(inliers, 0.0)
    for q in queries:  # variants interleaved query by query: the machine's load falls on all alike
        for m in modes:
            for v in variants:
                counts, s = verify(q.pairs[m], v)
                inliers[(v.name, m)].append(counts)
                seconds[(v.name, m)] += s
    stored = loc.calibration
    rows = []
    for m in modes:
        base = None
        for v in variants:
            key = (v.name, m)
            single, seq, top = recall1(loc, judge, gt, queries, m, inliers[key])
            base = base or top
            row = {
                "variant": v.name,
                "mode": m,
                "r1": single,
                "r1_seq": seq,
                "ms_per_candidate": 1e3 * seconds[key] / sum(len(q.ids) for q in queries),
                "ms_per_frame": 1e3 * seconds[key] / len(queries),
                "top1_changed": float(np.mean(np.array(top) != np.array(base))),
            }
            if args.own_calibration:
                own = measure_calibration(store, VariantMatcher(v))
                loc.calibration = own
                row["r1_own"], row["r1_seq_own"], _ = recall1(loc, judge, gt, queries, m, inliers[key])
                row["calibration_own"] = own.as_dict()
                loc.calibration = stored
            rows.append(row)
    loc.close()
    print(f"{args.map}: {len(queries)} queries, C={len(queries[0].ids)}, calibration {stored.as_dict()}")
    head = f"{'variant':34s} {'mode':8s} {'R@1':>5s} {'+seq':>5s} {'ms/cand':>7s} {'ms/frame':>8s}"
    head += f" {'top1 chg':>8s}"
    print(head + ("  own calib: R@1 +seq" if args.own_calibration else ""))
    for r in rows:
        line = (
            f"{r['variant']:34s} {r['mode']:8s} {100 * r['r1']:5.1f} {100 * r['r1_seq']:5.1f} "
            f"{r['ms_per_candidate']:7.2f} {r['ms_per_frame']:8.1f} {100 * r['top1_changed']:7.1f}%"
        )
        if args.own_calibration:
            line += f"  {100 * r['r1_own']:5.1f} {100 * r['r1_seq_own']:5.1f}"
        print(line)
    write_json({"map": args.map, "queries": args.queries, "rows": rows}, args.out)


if __name__ == "__main__":
    main()
