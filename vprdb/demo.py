"""The embedded demo: a synthetic street mapped by day, queried at dusk from a second traverse, evaluated.

The street is hard the way field data is hard (look-alike buildings, paving seen everywhere, another
lane, dusk light, camera shake, passers-by), so its table shows what each stage of the method adds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from .config import DEMO_QUERY, QuerySettings, SequenceSettings, map_settings
from .errors import VprdbError
from .evaluate import EvalReport, evaluate, load_ground_truth
from .models.matchers import ESTIMATORS
from .pipeline import Ingestor, calibrate_map
from .sources import open_source
from .store import MapStore
from .synthetic import DUSK, demo_street, write_demo

# The demo verifies with DEMO_QUERY so that it runs in a minute or two on 2 cores, where matching is
# nearly all its time: C = 10 candidates (the paper's 20 is a third of this 60-place map, and global
# retrieval holds most right places in its top 10) and OpenCV's USAC instead of the paper's RANSAC
# (about 3x faster per candidate here, the same Recall@1 in the global, vanilla and ES+PS rows).


@dataclass
class DemoResult:
    map_path: Path
    report: EvalReport
    ingest_rate: float
    top_c: int
    estimator: str | None  # None: the query default (`DEFAULT_ESTIMATOR`)


def run_demo(
    out: Path,
    frames: int = 60,
    seed: int = 0,
    top_c: int = DEMO_QUERY.top_c,
    estimator: str | None = DEMO_QUERY.estimator,
    log: Callable[[str], None] = lambda _: None,
    progress: Callable[[str, int, int], None] = lambda stage, done, total: None,
) -> DemoResult:
    """Write the demo street's daylight and dusk traverses, build a fresh map from the first, evaluate the
    second against it (`top_c` candidates verified with the geometric `estimator`; None: the query
    default).

    `progress(stage, done, total)` is called as places are ingested and queries evaluated.
    """
    if frames < 1:
        raise VprdbError(f"the demo needs at least 1 frame per traverse (got {frames})")
    if estimator is not None and estimator not in ESTIMATORS:
        raise VprdbError(f"unknown geometric estimator {estimator!r}; known: {', '.join(ESTIMATORS)}")
    QuerySettings(top_c=top_c)  # refuses a bad C before minutes of rendering
    street = demo_street(seed, frames)
    out.mkdir(parents=True, exist_ok=True)
    paths = write_demo(out, street, DUSK)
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
            top_c=top_c,
            estimator=estimator,
            sequence=SequenceSettings(),
            progress=lambda n: progress("query", n, frames),
        )
    return DemoResult(map_path, evaluation, report.rate, top_c, estimator)
