"""Milliseconds per image for every shipped encoder and extractor, per pair for every shipped matcher.

    python -m benchmarks.bench_models [--out FILE.json] [--image FILE] [--repeats 5] [--threads N]
                                      [--models a,b]

Each figure is the median of `--repeats` runs after one warm-up, at 640x480. The image is GardensPoint
reference Image050 when the real data is present (tests/datapaths.py), else a synthetic one. Matchers
run on the image against a known warp of it ("true pair", features from the first extractor they accept,
xfeat for any) and against an unrelated image ("wrong pair"): RANSAC runs all its iterations on a wrong
candidate, which is most of what a query verifies.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch

from vprdb.config import WORK_SIZE
from vprdb.models import REGISTRY, get_encoder, get_extractor, get_matcher
from vprdb.models.check import CHECK_HOMOGRAPHY, synthetic_image

from .common import GARDENS

REFERENCE = GARDENS / "reference"


def load_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path))
    if bgr is None:
        raise SystemExit(f"{path}: not a readable image")
    return cv2.resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), WORK_SIZE, interpolation=cv2.INTER_AREA)


def bench_images(image: Path | None) -> tuple[np.ndarray, np.ndarray, str]:
    """The benchmark image and an unrelated one, with a label for the report."""
    if image is not None:
        return load_rgb(image), synthetic_image(WORK_SIZE, seed=1), str(image)
    if (REFERENCE / "Image050.jpg").is_file() and (REFERENCE / "Image150.jpg").is_file():
        return load_rgb(REFERENCE / "Image050.jpg"), load_rgb(REFERENCE / "Image150.jpg"), "gardens Image050"
    return synthetic_image(WORK_SIZE, seed=0), synthetic_image(WORK_SIZE, seed=1), "synthetic"


def median_ms(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median wall and process-CPU milliseconds after one warm-up.

    On a shared machine wall time swings with the neighbours' load; CPU time much less so (torch's
    spinning worker threads still inflate it), so both are reported.
    """
    fn()  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        wall.append(1e3 * (time.perf_counter() - start))
        cpu.append(1e3 * (time.process_time() - start_cpu))
    return statistics.median(wall), statistics.median(cpu)


def main(
    image: Path | None = None, repeats: int = 5, names: list[str] | None = None, threads: int | None = None
) -> dict:
    if threads:
        torch.set_num_threads(threads)
    img, other, label = bench_images(image)
    warped = cv2.warpPerspective(img, CHECK_HOMOGRAPHY, WORK_SIZE)
    specs = [s for s in REGISTRY.values() if s.shipped and (not names or s.name in names)]
    features: dict[str, dict[str, object]] = {}

    def features_of(name: str) -> dict[str, object]:
        if name not in features:
            ext = get_extractor(name)
            views = {"image": img, "warped": warped, "other": other}
            features[name] = {k: ext.extract(v) for k, v in views.items()}
        return features[name]

    rows = []
    for spec in specs:
        row: dict[str, object] = {"name": spec.name, "kind": spec.kind}
        if spec.kind == "global":
            enc = get_encoder(spec.name)
            batch = img[None]
            if enc.needs_vocabulary:
                cells = enc.features(batch)
                enc.fit_vocabulary(cells.transpose(0, 2, 3, 1).reshape(-1, cells.shape[1]), 0)
            row["ms"], row["cpu_ms"] = median_ms(lambda enc=enc, batch=batch: enc.encode(batch), repeats)
            row["detail"] = "features + VLAD, per image"
        elif spec.kind == "local":
            ext = get_extractor(spec.name)
            row["ms"], row["cpu_ms"] = median_ms(lambda ext=ext: ext.extract(img), repeats)
            row["detail"] = f"{len(ext.extract(img))} keypoints, {ext.descriptor_dim}-D"
        else:
            extractor = (spec.extractors or ("xfeat",))[0]
            f = features_of(extractor)
            matcher = get_matcher(spec.name, extractor=extractor)
            q, r, o = f["image"], f["warped"], f["other"]
            row["ms"], row["cpu_ms"] = median_ms(lambda m=matcher, q=q, r=r: m.match(q, r), repeats)
            row["wrong_pair_ms"], row["wrong_pair_cpu_ms"] = median_ms(
                lambda m=matcher, q=q, o=o: m.match(q, o), repeats
            )
            true_inl, wrong_inl = matcher.match(q, r).num_inliers, matcher.match(q, o).num_inliers
            row["detail"] = f"{extractor} {len(q)}x{len(r)} kpts; inliers true {true_inl}, wrong {wrong_inl}"
        rows.append(row)
    return {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "torch_threads": torch.get_num_threads(),
        "image": label,
        "size": list(WORK_SIZE),
        "repeats": repeats,
        "models": rows,
    }


def print_table(result: dict) -> None:
    print(
        f"models at {result['size'][0]}x{result['size'][1]}, median of {result['repeats']} after warm-up, "
        f"{result['machine']}, torch threads {result['torch_threads']}, image: {result['image']}"
    )
    print(f"{'model':20s} {'kind':8s} {'ms':>9s} {'cpu ms':>9s} {'wrong ms':>9s}  detail")
    for row in result["models"]:
        wrong = f"{row['wrong_pair_ms']:9.1f}" if "wrong_pair_ms" in row else " " * 9
        times = f"{row['ms']:9.1f} {row['cpu_ms']:9.1f} {wrong}"
        print(f"{row['name']:20s} {row['kind']:8s} {times}  {row['detail']}")


def cli() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    parser.add_argument("--image", type=Path, help="benchmark image (resized to 640x480)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's choice)")
    parser.add_argument("--models", help="comma-separated registry names (default: every shipped model)")
    args = parser.parse_args()
    names = [n.strip() for n in args.models.split(",")] if args.models else None
    unknown = sorted(set(names or []) - set(REGISTRY))
    if unknown:
        parser.error(f"unknown models: {', '.join(unknown)}")
    result = main(args.image, args.repeats, names, args.threads)
    print_table(result)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    cli()
