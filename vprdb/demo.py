"""The embedded demo: a synthetic street mapped, queried from a second traverse, and evaluated."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from .config import SequenceSettings, map_settings
from .evaluate import EvalReport, evaluate, load_ground_truth
from .pipeline import Ingestor, calibrate_map
from .sources import open_source
from .store import MapStore
from .synthetic import StreetConfig, write_demo


@dataclass
class DemoResult:
    map_path: Path
    report: EvalReport
    ingest_rate: float


def run_demo(
    out: Path,
    frames: int = 60,
    seed: int = 0,
    log: Callable[[str], None] = lambda _: None,
    progress: Callable[[str, int, int], None] = lambda stage, done, total: None,
) -> DemoResult:
    """Write both traverses, build a fresh map from the first, evaluate the second against it.

    `progress(stage, done, total)` is called as places are ingested and queries evaluated.
    """
    out.mkdir(parents=True, exist_ok=True)
    paths = write_demo(out, StreetConfig(seed=seed, num_frames=frames))
    log(f"wrote {frames} reference and {frames} query frames under {out}")
    map_path = out / "demo.vprdb"
    for stale in (map_path, Path(f"{map_path}.wal")):
        stale.unlink(missing_ok=True)
    with MapStore.create(map_path, map_settings(position_kind="frames")) as store:

        def on_event(kind: str, payload: dict) -> None:
            if kind == "batch":
                progress("ingest", payload["ingested"], frames)

        report = Ingestor(store, events=on_event).run(
            open_source(str(paths.reference)), "reference", "synthetic, daylight"
        )
        log(f"ingested {report.ingested} places at {report.rate:.2f} img/s")
        calibrate_map(store)
    with MapStore.open(map_path, readonly=True) as store:
        evaluation = evaluate(
            store,
            open_source(str(paths.query)),
            load_ground_truth(paths.ground_truth),
            tolerance=2,
            sequence=SequenceSettings(),
            progress=lambda n: progress("query", n, frames),
        )
    return DemoResult(map_path, evaluation, report.rate)
