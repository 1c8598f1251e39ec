"""`query --sequence`: the causal place filter over a localizer's per-frame shortlists."""

from __future__ import annotations

import time

import numpy as np

from .. import scoring
from ..config import SequenceSettings
from ..errors import VprdbError
from ..sequence import build_filter
from .query import Localizer, QueryResult


class TrajectoryTracker:
    """`query --sequence`: a causal place filter over a Localizer's per-frame shortlists.

    It starts afresh every `reset_every` frames (0: never) and after a pause longer than `reset_gap_s`
    between frames (a new batch of files in a watched folder is a new stream).
    """

    def __init__(
        self,
        localizer: Localizer,
        settings: SequenceSettings = SequenceSettings(),
        reset_every: int = 0,
        reset_gap_s: float = 30.0,
    ) -> None:
        if not isinstance(reset_every, int) or reset_every < 0:
            raise VprdbError(f"reset_every must be an integer >= 0, 0 for never (got {reset_every!r})")
        self.localizer = localizer
        view = localizer.view
        aligned = localizer.settings.aligned_traverses
        self.filter = build_filter(view.traverse_ids, view.seq_index, settings, aligned)
        self.reset_every = reset_every
        self.reset_gap_s = reset_gap_s
        self.frames = 0
        self.last_time: float | None = None

    def plausible(self, place_ids: np.ndarray) -> np.ndarray:
        """(C,) which of the coming frame's shortlist (place ids, retrieval order) are worth verifying."""
        view = self.localizer.view
        if self._restarts_now(time.monotonic()):
            return np.ones(len(place_ids), bool)
        return self.filter.plausible(np.array([view.row[int(p)] for p in place_ids], int))

    def _restarts_now(self, now: float) -> bool:
        return bool(
            (self.reset_every and self.frames and self.frames % self.reset_every == 0)
            or (self.last_time is not None and now - self.last_time > self.reset_gap_s)
        )

    def step(self, result: QueryResult, now: float | None = None) -> dict:
        now = time.monotonic() if now is None else now
        restarted = self._restarts_now(now)
        if restarted:
            self.filter.reset()
        self.frames += 1
        self.last_time = now
        view = self.localizer.view
        rows = np.array([view.row[c.place_id] for c in result.candidates], int)
        scores = np.array([c.paper_score for c in result.candidates])
        out = self.filter.update(rows, scores, frame_answer=int(rows[0]))  # the frame's own top-1
        meta = self.localizer.place_meta
        confidence = scoring.sequence_confidence(
            out.mass,
            result.confidence,
            out.trusted == "sequence",
            self.filter.within_reach(out.answer, int(rows[0])),  # rows[0]: the frame's own top-1
        )
        return {
            "place": meta(int(view.place_ids[out.place])),
            "answer": meta(int(view.place_ids[out.answer])),
            "confidence": round(confidence, 4),
            "mass": round(out.mass, 4),
            "speed": out.speed,
            "trusted": out.trusted,
            "jumped": out.jumped,
            "reset": bool(restarted),
        }
