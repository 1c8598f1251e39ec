"""Writing evaluation rows: CSV and the top-X sweep plot."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

from .table import EvalRow


def write_csv(rows: Sequence[EvalRow], path: str | Path) -> None:
    dicts = [r.as_dict() for r in rows]
    keys = list(dict.fromkeys(k for d in dicts for k in d))
    with Path(path).open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        writer.writerows(dicts)


def plot_sweep(rows: Sequence[EvalRow], path: str | Path) -> None:
    """Recall@1 against top X for PS and ES+PS, with storage on a second axis (the paper's Fig. 4 shape)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    fig.savefig(path, dpi=120)
    plt.close(fig)
