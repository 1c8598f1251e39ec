"""Writing evaluation rows: CSV, the per-query CSV, and the top-X sweep, precision-recall and Recall@N
plots."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .collect import QueryTrace
from .precision import first_correct_rank, recall_curve
from .table import EvalRow, FilteredAnswers

Key = tuple[str, str, int | None]


def _key(row: EvalRow) -> Key:
    return (row.matcher, row.mode, row.top_x)


def _label(row: EvalRow) -> str:
    return row.mode if row.mode == "global" else f"{row.mode} {row.matcher}"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_csv(rows: Sequence[EvalRow], path: str | Path) -> None:
    dicts = [r.as_dict() for r in rows]
    keys = list(dict.fromkeys(k for d in dicts for k in d))
    with Path(path).open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        writer.writerows(dicts)


def plot_sweep(rows: Sequence[EvalRow], path: str | Path) -> None:
    """Recall@1 against top X for PS and ES+PS, with storage on a second axis (the paper's Fig. 4 shape)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    ax2 = ax.twinx()
    for (mode, matcher), style in zip(
        sorted({(r.mode, r.matcher) for r in rows}), ["-o", "-s", "-^", "-v"] * 4, strict=False
    ):
        sel = sorted((r for r in rows if (r.mode, r.matcher) == (mode, matcher)), key=lambda r: r.top_x)
        xs = [r.top_x for r in sel]
        ax.plot(xs, [100 * r.recall[1] for r in sel], style, label=f"{mode} {matcher} R@1")
        ax2.plot(xs, [r.storage for r in sel], style, alpha=0.35, label=f"{mode} storage")
    ax.set_xlabel("top X clusters kept")
    ax.set_ylabel("Recall@1 (%)")
    ax2.set_ylabel("storage (kept / all descriptors)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)


def write_per_query(
    rows: Sequence[EvalRow],
    traces: Mapping[Key, Sequence[QueryTrace]],
    correct: Mapping[Key, Sequence[np.ndarray]],
    places: Mapping[int, tuple[str, int]],
    path: str | Path,
    filtered: Mapping[Key, FilteredAnswers] | None = None,
) -> None:
    """One line per query and table row: its answer, whether it is right, its score, its confidence
    (empty for the global row) and the rank of the first correct candidate (empty when none of the
    shortlist is). A +seq row (mode "MODE +seq", from `filtered`) gives the filter's answer and
    confidence, and no score: the filter ranks by belief, not by a score of the frame."""
    filtered = filtered or {}
    with Path(path).open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(
            ("mode", "matcher", "query", "answer_place", "answer_traverse", "answer_index", "correct",
             "score", "confidence", "first_correct_rank")
        )  # fmt: skip
        for row in rows:
            if _key(row) not in traces or (row.sequence and _key(row) not in filtered):
                continue
            lines = traces[_key(row)]
            if row.sequence:
                f = filtered[_key(row)]
                items = list(zip(f.place_ids, f.flags, [None] * len(lines), f.confidence, strict=True))
            else:
                items = [
                    (t.place_ids, flags, t.top_score, t.confidence)
                    for t, flags in zip(lines, correct[_key(row)], strict=True)
                ]
            mode = f"{row.mode} +seq" if row.sequence else row.mode
            for trace, (ranked, flags, score, confidence) in zip(lines, items, strict=True):
                answer = int(ranked[0]) if len(ranked) else None
                traverse, index = places.get(answer, ("", "")) if answer is not None else ("", "")
                rank = first_correct_rank(flags)
                writer.writerow(
                    (mode, row.matcher, trace.name, "" if answer is None else answer, traverse, index,
                     int(bool(flags[:1].any())), "" if score is None else f"{score:.6g}",
                     "" if np.isnan(confidence) else f"{confidence:.4f}", "" if rank is None else rank)
                )  # fmt: skip


def plot_pr(rows: Sequence[EvalRow], path: str | Path) -> None:
    """Precision against recall of trusting the top-1 by its score, one curve per table row."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for row in rows:
        if row.pr is None or not len(row.pr.recall):
            continue
        label = f"{_label(row)} (AP {row.pr.average_precision:.2f})"
        ax.step(np.r_[0.0, row.pr.recall], np.r_[1.0, row.pr.precision], where="post", label=label)
    ax.set_xlabel("recall (correct top-1 accepted / queries)")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1.01)
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)


def plot_recall(
    rows: Sequence[EvalRow], correct: Mapping[Key, Sequence[np.ndarray]], path: str | Path
) -> None:
    """Recall@N for N = 1 .. the shortlist length, one curve per table row."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for row in rows:
        if row.sequence or _key(row) not in correct:
            continue
        curve = recall_curve(list(correct[_key(row)]))
        ax.plot(np.arange(1, len(curve) + 1), 100 * curve, "-o", markersize=3, label=_label(row))
    ax.set_xlabel("N (candidates considered)")
    ax.set_ylabel("Recall@N (%)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)
