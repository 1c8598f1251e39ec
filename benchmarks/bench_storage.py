"""Bytes per place: image, residuals, global descriptor, cluster map, keypoints; vanilla vs ES+PS-compacted.

    python -m benchmarks.bench_storage [--out FILE.json] [--quick] [--map FILE.vprdb]

The map is bench_pipeline's cached reference map (GardensPoint day_right, else the synthetic street),
built first when missing. Keypoint bytes are what a keypoint row holds per keypoint (xy float32 x 2,
descriptor float16 x dim, score float16); ES+PS-compacted keeps only the rows of each place's kept
clusters (its selection under the map's current utility). Table totals come from MapStore.table_bytes().
Target: ES+PS keypoint storage <= 0.6x vanilla.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vprdb.store import MapStore

from .common import machine, parser, print_targets, target, write_json


def measure(map_path: Path, sample: int = 500) -> dict:
    with MapStore.open(map_path, readonly=True) as store, store.hold():
        place_ids, counts = store.keypoint_counts()
        n = len(place_ids)
        pick = place_ids[np.linspace(0, n - 1, min(n, sample)).astype(int)]
        image = float(np.mean([len(store.place_image(int(p))) for p in pick]))
        assignment = float(np.mean([store.place_assignment(int(p)).nbytes for p in pick]))
        rows = store.utility_rows()
        first = store.keypoints([int(place_ids[0])])[int(place_ids[0])][0]
        dim = first.descriptors.shape[1]
        per_keypoint = 2 * 4 + 2 * dim + 2
        view = store.utility_view()
        order = np.array([view.row[int(p)] for p in place_ids], int)
        kept = {mode: view.kept_masks(mode)[order] for mode in ("es", "ps", "es+ps")}
        k = store.settings.num_clusters
        sweep = {
            mode: [
                float((view.kept_masks(mode, top_x=x)[order] * counts).sum() / counts.sum())
                for x in range(1, k + 1)
            ]
            for mode in ("ps", "es+ps")
        }
        high_es = int(view.es_high.sum())
        tables = store.table_bytes()
        settings = store.settings
    vanilla = float(counts.sum()) / n * per_keypoint
    keypoints = {"vanilla": vanilla}
    keypoints |= {m: float((k * counts).sum()) / n * per_keypoint for m, k in kept.items()}
    per_place = {
        "image_jpeg": image,
        "global_vlad": rows.vlad.nbytes / n,
        "residuals": rows.residuals.nbytes / n,
        "cluster_map": assignment,
        "keypoints_vanilla": vanilla,
        "keypoints_es+ps": keypoints["es+ps"],
    }
    return {
        "map": str(map_path),
        "places": n,
        "keypoints_per_place": float(counts.sum()) / n,
        "descriptor_dim": int(dim),
        "bytes_per_keypoint": per_keypoint,
        "settings": {"extractor": settings.extractor, "max_keypoints": settings.max_keypoints},
        "per_place_bytes": per_place,
        "keypoint_bytes_by_mode": keypoints,
        "high_es_clusters": high_es,
        "kept_fraction_by_top_x": sweep,
        "table_bytes": tables,
        "table_bytes_per_place": {k: v / n for k, v in tables.items()},
    }


def main(map_path: Path | None, quick: bool) -> dict:
    if map_path is None:
        from .bench_pipeline import dataset, reference_map

        map_path, _ = reference_map(dataset(quick))
    result = {"benchmark": "storage", "machine": machine(), **measure(map_path)}
    kb = result["keypoint_bytes_by_mode"]
    result["targets"] = [target("keypoint storage ES+PS / vanilla", kb["es+ps"] / kb["vanilla"], 0.6, "x")]
    return result


def print_table(result: dict) -> None:
    print(
        f"storage of {result['map']}: {result['places']} places, {result['keypoints_per_place']:.0f} "
        f"keypoints a place ({result['settings']['extractor']}, {result['descriptor_dim']}-d float16, "
        f"{result['bytes_per_keypoint']} B each)"
    )
    print(f"{'part':22s} {'bytes/place':>12s}")
    for name, value in result["per_place_bytes"].items():
        print(f"{name:22s} {value:12.0f}")
    kb = result["keypoint_bytes_by_mode"]
    ratios = ", ".join(f"{m} {v / kb['vanilla']:.3f}" for m, v in kb.items())
    print(f"keypoints kept by mode, / vanilla: {ratios}")
    print(
        f"high-ES clusters X' = {result['high_es_clusters']} (ES+PS keeps the top X'-1 by default); "
        "kept keypoint fraction by top X:"
    )
    for mode, fractions in result["kept_fraction_by_top_x"].items():
        print(f"  {mode:6s} " + " ".join(f"{x + 1}:{f:.2f}" for x, f in enumerate(fractions)))
    print(
        "table bytes per place (blobs + 8 B per other value): "
        + ", ".join(f"{k} {v:.0f}" for k, v in result["table_bytes_per_place"].items())
    )
    print_targets(result["targets"])


if __name__ == "__main__":
    p = parser(__doc__)
    p.add_argument("--map", type=Path, help="measure this map instead")
    args = p.parse_args()
    res = main(args.map, args.quick)
    print_table(res)
    write_json(res, args.out)
