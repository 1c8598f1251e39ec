"""`vprdb query`'s stream: frames in, one JSON-ready line per frame out (a bad frame gives an error line)."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from ..sources import Frame
from .query import Localizer, QueryResult, localize_frames
from .tracking import TrajectoryTracker


@dataclass
class StreamAnswer:
    """One frame's answer: the line to print, and the result behind it (None for a bad frame)."""

    frame: Frame
    line: dict
    result: QueryResult | None


def result_json(localizer: Localizer, frame: Frame, result: QueryResult, with_top: bool) -> dict:
    """One query's JSON line: the frame, the best place, its scores, and per-stage timings.

    "confidence" in [0, 1] is how likely "place" is right (see `vprdb eval`'s threshold for 99% precision);
    "score" is what the ranking sorted by (fused: robust z units, higher is better; paper: equal to
    "paper_score", inliers / (query + candidate keypoints), in [0, 1]). A live source's frame also says
    "dropped": the frames it skipped since the one answered before.
    """
    meta = localizer.place_meta
    best = result.best
    out = {
        **_frame_head(frame),
        "place": meta(best.place_id),
        "confidence": round(result.confidence, 4),
        "score": round(best.score, 5),
        "paper_score": round(best.paper_score, 5),
        "inliers": best.inliers,
        "query_keypoints": result.query_keypoints,
        "timings_ms": {k: round(v, 2) for k, v in result.timings_ms.items()},
    }
    if with_top:
        out["top"] = [
            {
                "place_id": c.place_id,
                "score": round(c.score, 5),
                "paper_score": round(c.paper_score, 5),
                "inliers": c.inliers,
                "kept_keypoints": c.kept_keypoints,
                "global_distance": round(c.global_distance, 5),
            }
            for c in result.candidates
        ]
    return out


def _frame_head(frame: Frame) -> dict:
    """What names the frame in its line; "dropped" only for a live source's frames."""
    return {"frame": frame.name} if frame.dropped is None else {"frame": frame.name, "dropped": frame.dropped}


def answer_stream(
    localizer: Localizer,
    frames: Iterable[Frame],
    *,
    tracker: TrajectoryTracker | None = None,
    with_top: bool = False,
    keep_matches: bool = False,
) -> Iterator[StreamAnswer]:
    """Localize each frame; with a tracker each line gains "sequence" (the filtered trajectory's answer)."""
    plausible = tracker.plausible if tracker is not None else None
    for frame, result, error in localize_frames(localizer, frames, keep_matches, plausible):
        if error:
            yield StreamAnswer(frame, {**_frame_head(frame), "error": error}, None)
            continue
        line = result_json(localizer, frame, result, with_top)
        if tracker is not None:
            line["sequence"] = tracker.step(result)
        yield StreamAnswer(frame, line, result)
