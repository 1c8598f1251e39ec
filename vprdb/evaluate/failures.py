"""The visual report of `vprdb eval --report`: the worst queries of one row as image strips.

Each strip is wrong answer | query | first correct candidate, the query in the middle so that both
places' inlier matches (what the viewer draws, from `Localizer.rematch`) run to it: red to the wrong
answer, green to the correct place. A reader sees what the wrong place matched and what the right one
lacked without starting a server.
"""

from __future__ import annotations

import csv
import dataclasses
import html
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .. import overlays
from ..config import PER_PLACE_MODES, QuerySettings
from ..errors import VprdbError
from ..images import decode_jpeg
from ..pipeline import Localizer, prepare_frame
from ..render import write_png
from ..sources import Frame
from ..store import MapStore
from ..types import MatchResult
from .collect import QueryTrace
from .ground_truth import Correctness

PANEL_WIDTH = 400  # pixels per panel in a strip (images are scaled to it, keeping their aspect)
MAX_LINES = 60  # inlier lines drawn per place: hundreds hide the images (the caption gives the count)
LISTING_COLUMNS = (
    "rank", "query", "strip", "answer_place", "answer_traverse", "answer_index", "answer_score",
    "answer_inliers", "correct_place", "correct_traverse", "correct_index", "correct_rank", "correct_inliers",
)  # fmt: skip


def worst_queries(traces: Sequence[QueryTrace], correct: Sequence[np.ndarray], count: int) -> list[int]:
    """Indices of the queries whose top-1 is wrong, worst first, at most `count`.

    Worst: the first correct candidate ranked deepest, a query with none in its shortlist deepest of
    all; among equals, the wrong answer with the highest score first (the most confident mistake).
    Right answers are left out: there is no failure to show.
    """
    wrong = [
        i
        for i, (trace, flags) in enumerate(zip(traces, correct, strict=True))
        if len(trace.place_ids) and not bool(np.asarray(flags)[:1].any())
    ]

    def badness(i: int) -> tuple[int, float]:
        hits = np.flatnonzero(np.asarray(correct[i], bool))
        depth = int(hits[0]) if len(hits) else len(correct[i])
        score = traces[i].top_score
        return depth, score if np.isfinite(score) else -np.inf

    return sorted(wrong, key=lambda i: tuple(-v for v in badness(i)))[: max(0, count)]


@dataclass(frozen=True)
class FailureReport:
    """What `eval --report` asks for: the folder, how many strips, and the row they show.

    `mode` None: es+ps, what `vprdb query` answers with, when it is evaluated, else the first evaluated
    mode of per-place selection (the row of the map's default matcher).
    """

    folder: Path
    count: int = 20
    mode: str | None = None

    def __post_init__(self) -> None:
        if self.count < 1:
            raise VprdbError(f"--report-count must be >= 1 (got {self.count})")
        if self.folder.exists() and not self.folder.is_dir():
            raise VprdbError(f"--report {self.folder}: is a file; give a folder")

    def pick_mode(self, modes: Sequence[str]) -> str:
        usable = [m for m in modes if m in PER_PLACE_MODES]
        if self.mode is not None and self.mode not in usable:
            raise VprdbError(
                f"--report-mode {self.mode}: not among the evaluated modes of per-place selection "
                f"({', '.join(usable) or 'none'})"
            )
        if not usable:
            raise VprdbError(
                f"--report shows a row of local matching: evaluate one of {', '.join(PER_PLACE_MODES)}"
            )
        return self.mode or (QuerySettings.mode if QuerySettings.mode in usable else usable[0])


@dataclass(frozen=True)
class Panel:
    """One side of a strip: a place, where it sits, how it ranked and what it matched."""

    place_id: int | None
    label: str
    rank: int | None = None
    inliers: int | None = None


def write_failure_report(
    store: MapStore,
    frames: Sequence[Frame],
    judge: Correctness,
    traces: Sequence[QueryTrace],
    correct: Sequence[np.ndarray],
    settings: QuerySettings,
    request: FailureReport,
) -> list[Path]:
    """Draw the strips of the worst queries of one row (its traces and flags, the query `settings` that
    re-match them) into the request's folder, with index.csv and index.html listing them; returns the
    strips' paths."""
    folder = request.folder
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise VprdbError(f"--report {folder}: cannot create the folder ({e.strerror})") from None
    by_name = {f.name: f for f in frames}
    worst = worst_queries(traces, correct, request.count)
    localizer = Localizer(store, settings)
    written, lines = [], []
    try:
        for rank, i in enumerate(worst, start=1):
            trace, flags = traces[i], np.asarray(correct[i], bool)
            image, _ = prepare_frame(by_name[trace.name], store.settings)
            hits = np.flatnonzero(flags)
            answer = Panel(int(trace.place_ids[0]), "answer", 1)
            if len(hits):
                right = Panel(int(trace.place_ids[hits[0]]), f"correct, rank {hits[0] + 1}", int(hits[0]) + 1)
            else:
                found = _nearest_correct(judge, trace.name)
                shortlist = f"correct, not in the top {len(trace.place_ids)}"
                right = Panel(found, shortlist if found is not None else "no correct place in the map")
            path = folder / f"{rank:02d}_{_file_stem(trace.name)}.png"
            answer, right = _draw(localizer, image, trace, answer, right, path)
            written.append(path)
            lines.append(
                {
                    "rank": rank,
                    "query": trace.name,
                    "strip": path.name,
                    "answer_score": f"{trace.top_score:.6g}",
                    **_columns(localizer, "answer", answer),
                    **_columns(localizer, "correct", right),
                }
            )
    finally:
        localizer.close()
    wrong = sum(not bool(np.asarray(c)[:1].any()) for c in correct)
    _write_listing(folder, lines, f"{len(lines)} of the {wrong} wrong answers among {len(traces)} queries")
    return written


def _columns(localizer: Localizer, prefix: str, panel: Panel) -> dict[str, object]:
    """The listing's columns of one side: its place, where it lies, its rank and inliers."""
    meta = localizer.place_meta(panel.place_id) if panel.place_id is not None else {}
    values = {
        "place": panel.place_id,
        "traverse": meta.get("traverse"),
        "index": meta.get("seq_index"),
        "inliers": panel.inliers,
    }
    if prefix == "correct":
        values["rank"] = panel.rank
    return {f"{prefix}_{k}": "" if v is None else v for k, v in values.items()}


def _nearest_correct(judge: Correctness, name: str) -> int | None:
    """A correct place retrieval missed: of all the map's correct places, the one nearest the truth."""
    ids = np.array(sorted(judge.row), np.int64)
    target = judge.target(name)
    ok = ids[judge.flags(target, ids)]
    if not len(ok):
        return None
    rows = np.array([judge.row[int(p)] for p in ok])
    if judge.gt.kind == "index":
        distance = np.abs(judge.seq[rows][:, None] - np.atleast_1d(target)[None, :]).min(axis=1)
    else:
        distance = np.linalg.norm(judge.positions[rows] - target, axis=1)
    return int(ok[np.argmin(distance)])


def _draw(
    localizer: Localizer, image: np.ndarray, trace: QueryTrace, answer: Panel, right: Panel, path: Path
) -> tuple[Panel, Panel]:
    """One strip: wrong answer | query | correct place, each side's inliers drawn to the query; returns
    the panels with their inlier counts."""
    scale = PANEL_WIDTH / image.shape[1]
    features, answer_match = localizer.rematch(image, answer.place_id)
    answer = dataclasses.replace(answer, inliers=answer_match.num_inliers)
    right_image, right_side = np.full_like(image, 200), None
    if right.place_id is not None:
        _, right_match = localizer.rematch(image, right.place_id)
        right = dataclasses.replace(right, inliers=right_match.num_inliers)
        right_image, right_side = (
            _place_image(localizer, right.place_id),
            _side(localizer, right, right_match, scale),
        )
    strip = overlays.match_panels(
        _scaled(_place_image(localizer, answer.place_id), scale),
        _scaled(image, scale),
        _scaled(right_image, scale),
        features.keypoints * scale,
        _side(localizer, answer, answer_match, scale),
        right_side,
    )
    width, gap = int(round(image.shape[1] * scale)), overlays.default_conf["gap"]
    texts = [
        f"{_caption(localizer, answer)}, score {trace.top_score:.3g}",
        f"query {trace.name}",
        _caption(localizer, right),
    ]
    columns = [(k * (width + gap), width, _ascii(t)) for k, t in enumerate(texts)]
    write_png(path, overlays.caption_columns(strip, columns))
    return answer, right


def _caption(localizer: Localizer, panel: Panel) -> str:
    if panel.place_id is None:
        return panel.label
    meta = localizer.place_meta(panel.place_id)
    return f"{panel.label}: {meta['traverse']} #{meta['seq_index']}, {panel.inliers} inliers"


def _side(localizer: Localizer, panel: Panel, match: MatchResult, scale: float):
    """A place's keypoints at the strip's scale and at most `MAX_LINES` of its inliers, evenly spread."""
    keypoints = localizer.cache.get([panel.place_id])[panel.place_id].keypoints
    inliers = np.flatnonzero(match.inliers)
    drawn = inliers[np.linspace(0, len(inliers) - 1, min(len(inliers), MAX_LINES)).round().astype(int)]
    return keypoints * scale, match.matches[drawn], np.ones(len(drawn), bool)


def _place_image(localizer: Localizer, place_id: int) -> np.ndarray:
    return decode_jpeg(localizer.store.place_image(place_id))


def _scaled(image: np.ndarray, scale: float) -> np.ndarray:
    size = (int(round(image.shape[1] * scale)), int(round(image.shape[0] * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def _ascii(text: str) -> str:
    """OpenCV draws ASCII only."""
    return text.encode("ascii", "replace").decode("ascii")


def _file_stem(name: str) -> str:
    """A query name as a safe file-name stem."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", Path(name).stem)[:80] or "query"


def _write_listing(folder: Path, lines: list[dict], summary: str) -> None:
    try:
        with (folder / "index.csv").open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=LISTING_COLUMNS)
            writer.writeheader()
            writer.writerows(lines)
        (folder / "index.html").write_text(_html(lines, summary))
    except OSError as e:
        raise VprdbError(f"{folder}: cannot write the report listing ({e.strerror})") from None


def _html(lines: list[dict], summary: str) -> str:
    items = "\n".join(
        f"<h2>{line['rank']}. {html.escape(line['query'])}</h2>\n<p>{html.escape(_describe(line))}</p>\n"
        f'<img src="{html.escape(line["strip"])}" alt="{html.escape(line["query"])}">'
        for line in lines
    )
    return (
        '<!doctype html>\n<html><head><meta charset="utf-8"><title>vprdb eval report</title>\n'
        "<style>body{font-family:sans-serif} img{max-width:100%}</style></head><body>\n"
        f"<h1>{html.escape(summary)}, worst first</h1>\n"
        "<p>wrong answer (red: its inlier matches) | query | first correct candidate (green)</p>\n"
        f"{items}\n</body></html>\n"
    )


def _describe(line: dict) -> str:
    answer = (
        f"answer: place {line['answer_place']} ({line['answer_traverse']} #{line['answer_index']}), "
        f"{line['answer_inliers']} inliers, score {line['answer_score']}"
    )
    if line["correct_place"] == "":
        return f"{answer}; no correct place in the map"
    rank = "not in the shortlist" if line["correct_rank"] == "" else f"rank {line['correct_rank']}"
    return (
        f"{answer}; first correct: place {line['correct_place']} ({line['correct_traverse']} "
        f"#{line['correct_index']}), {rank}, {line['correct_inliers']} inliers"
    )
