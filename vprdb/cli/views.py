"""Commands that show a map: serve (the web view) and render (a place's overlay to PNG)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ..config import QuerySettings
from .app import QUERY_DEFAULTS, MapArg, app, check_new_file, check_port, err, user_errors

# ------------------------------------------------------------------------------------------------ view


@app.command()
def serve(
    map: MapArg,
    host: Annotated[
        str, typer.Option(help="Address to bind; the default keeps the view on this machine.")
    ] = "127.0.0.1",
    port: Annotated[
        int, typer.Option(help="Port of the web view (the next free one if taken; 0: any free port).")
    ] = 8080,
    mode: Annotated[
        str, typer.Option(help="Selection mode used to answer uploaded query images.")
    ] = QUERY_DEFAULTS.mode,
) -> None:
    """Browse a map in the web browser: utility masks, kept keypoints, and matches of queries.

    Shows only images stored in the map. Upload a query image in the page to see why it matched.
    """
    from ..viewer import serve as serve_map

    with user_errors():
        check_port(port)
        viewer = serve_map(map, host=host, port=port, block=False, query=QuerySettings(mode=mode))
        if port and viewer.server.get_port() != port:
            err.print(f"port {port} is in use", highlight=False)
        err.print(f"serving {map} on {viewer.url} (Ctrl-C stops)", soft_wrap=True, highlight=False)
        viewer.wait_for_ctrl_c()


@app.command()
def render(
    map: MapArg,
    place: Annotated[int, typer.Option(help="Place id (see `vprdb utility` or the web view).")],
    overlay: Annotated[str, typer.Option(help="es, ps, keypoints, clusters or image.")] = "es",
    out: Annotated[Path, typer.Option(help="PNG file to write (an existing one only with --force).")] = Path(
        "place.png"
    ),
    force: Annotated[bool, typer.Option("--force", help="Overwrite --out if it exists.")] = False,
    mode: Annotated[
        str, typer.Option(help="Selection mode for the keypoints overlay.")
    ] = QUERY_DEFAULTS.mode,
) -> None:
    """Write a place's overlay (the same as the web view's) to a PNG, for reports."""
    from ..render import render_place, write_png
    from ..store import MapStore

    with user_errors():
        check_new_file(out, force, "--out")
        with MapStore.open(map, readonly=True) as store:
            written = write_png(out, render_place(store, place, overlay, mode))
    err.print(f"wrote {written}")
