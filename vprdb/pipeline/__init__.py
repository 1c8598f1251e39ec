"""The two data flows that compose sources, models, utility and store.

ingest (`ingest.py`):   frame -> decode -> encode_global -> extract_local -> utility update -> store
query (`query.py`):     frame -> decode -> encode_global -> retrieve top C -> load kept keypoints -> match
                        -> score -> rerank
tracking (`tracking.py`): the causal place filter over a query stream's shortlists (`query --sequence`)
estimation (`estimation.py`): the sampled utility estimator's ingest state; moving a map between engines
stream (`stream.py`): a query stream's answers as JSON-ready lines (`vprdb query`)
"""

from .calibration import calibrate_map, measure_calibration, refresh_calibration
from .components import build_encoder, build_extractor, build_matcher
from .estimation import SampledMapState, switch_estimator
from .frames import prepare_frame
from .ingest import Ingestor, IngestReport, MapUtilityState, PreparedFrame, load_state
from .query import Candidate, KeptKeypointCache, Localizer, QueryResult, localize_frames
from .stream import StreamAnswer, answer_stream, result_json
from .tracking import TrajectoryTracker

__all__ = [
    "Candidate",
    "IngestReport",
    "Ingestor",
    "KeptKeypointCache",
    "Localizer",
    "MapUtilityState",
    "PreparedFrame",
    "QueryResult",
    "SampledMapState",
    "StreamAnswer",
    "TrajectoryTracker",
    "answer_stream",
    "build_encoder",
    "calibrate_map",
    "build_extractor",
    "build_matcher",
    "load_state",
    "localize_frames",
    "measure_calibration",
    "prepare_frame",
    "refresh_calibration",
    "result_json",
    "switch_estimator",
]
