"""Writing evaluation rows: CSV, the per-query CSV, and the top-X sweep, precision-recall and Recall@N
plots."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .collect import QueryTrace
from .precision import first_correct_rank, recall_curve
from .table import EvalRow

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
) -> None:
    """One line per query and table row: its answer, whether it is right, its score, its confidence
    (empty for the global row) and the rank of the first correct candidate (empty when none of the
    shortlist is)."""
    with Path(path).open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(
            ("mode", "matcher", "query", "answer_place", "answer_traverse", "answer_index", "correct",
             "score", "confidence", "first_correct_rank")
        )  # fmt: skip
        for row in rows:
            if row.sequence or _key(row) not in traces:
                continue
            for trace, flags in zip(traces[_key(row)], correct[_key(row)], strict=True):
                answer = int(trace.place_ids[0]) if len(trace.place_ids) else None
                traverse, index = places.get(answer, ("", "")) if answer is not None else ("", "")
                rank = first_correct_rank(flags)
                confidence = "" if np.isnan(trace.confidence) else f"{trace.confidence:.4f}"
                writer.writerow(
                    (row.mode, row.matcher, trace.name, "" if answer is None else answer, traverse, index,
                     int(bool(flags[:1].any())), f"{trace.top_score:.6g}", confidence,
                     "" if rank is None else rank)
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
