"""The model registry and the embedded demo."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table
from rich.text import Text

from ..config import DEFAULT_ESTIMATOR, DEMO_QUERY
from .app import app, check_new_folder, err, progress_bar, user_errors, visible
from .localize import eval_table

# ---------------------------------------------------------------------------------------------- models


@app.command()
def models(
    check: Annotated[
        bool, typer.Option(help="Load every shipped model and run it once; exit 1 on any failure.")
    ] = False,
    image: Annotated[
        Path | None, typer.Option(help="Image to run the check on (default: a synthetic one).")
    ] = None,
) -> None:
    """List the model registry (name, kind, weights, licence); --check loads and times each one."""
    from ..models import list_models

    table = Table(title="vprdb models")
    for col in ("name", "kind", "weights", "licence"):
        table.add_column(col)
    for spec in list_models():
        table.add_row(spec.name, spec.kind, spec.weights, spec.licence)
    err.print(table)
    if not check:
        return
    from ..models.check import check_models

    with user_errors():
        img = None
        if image is not None:
            from ..images import decode_image, to_working

            img = to_working(decode_image(image.read_bytes(), str(image)))
        results = check_models(img)
    failed = 0
    for name, ok, ms, message in results:
        failed += not ok
        status = Text.assemble(
            f"{name:20s} ", ("ok", "green") if ok else ("FAILED", "red"), f" {ms:8.1f} ms  {visible(message)}"
        )
        err.print(status, highlight=False)
    if failed:
        raise typer.Exit(1)


# ------------------------------------------------------------------------------------------------ demo


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Folder for the synthetic traverses and the demo map.")] = Path(
        "demo"
    ),
    frames: Annotated[int, typer.Option(help="Frames per traverse.")] = 60,
    seed: Annotated[int, typer.Option(help="Seed of the synthetic street.")] = 0,
    top_c: Annotated[
        int, typer.Option(help="Candidates verified per query (the paper's 20 takes about twice as long).")
    ] = DEMO_QUERY.top_c,
    estimator: Annotated[
        str | None,
        typer.Option(
            help="Geometric verifier: usac_accurate, fundamental (the query default) or ransac (the paper's)."
        ),
    ] = DEMO_QUERY.estimator,
) -> None:
    """The whole job on an embedded synthetic street: map it by day, query it at dusk, evaluate.

    The street is hard the way field data is: look-alike buildings and paving seen at every place, and a
    query traverse from another lane at dusk with camera shake and passers-by. So its table shows what each
    stage adds: global retrieval alone against local verification, the storage ES/PS utility saves, and
    the sequence filter (+seq rows) over single frames. The same seed gives the same frames, recall and
    storage.
    """
    from ..demo import run_demo

    with user_errors():
        check_new_folder(out, "--out")
    with user_errors(), progress_bar() as bar:
        tasks = {
            "ingest": bar.add_task("ingest reference", total=frames, rate=""),
            "query": bar.add_task("query + evaluate", total=frames, rate=""),
        }
        result = run_demo(
            out,
            frames=frames,
            seed=seed,
            top_c=top_c,
            estimator=estimator,
            log=bar.console.print,
            progress=lambda stage, done, total: bar.update(tasks[stage], completed=done, total=total),
        )
    err.print(
        eval_table(
            result.report.rows,
            f"synthetic street at dusk: {result.report.queries} queries, tolerance 2 frames, "
            f"C={result.top_c}, {result.estimator or DEFAULT_ESTIMATOR}",
        )
    )
    err.print(
        f"\nmap: {result.map_path}\nopen the web view:  vprdb serve {result.map_path}   "
        "(.venv/bin/vprdb if the environment is not activated; then browse http://127.0.0.1:8080)"
    )
