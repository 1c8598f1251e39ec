"""The `vprdb` command line: each command parses, calls one library function, prints.

Human output (rich) goes to stderr; machine output (JSON lines) to stdout, so `vprdb query ... | jq` works.
Commands live by what they act on: `maps` (make, fill, inspect, maintain), `localize` (query, eval),
`views` (serve, render), `extras` (models, demo).
"""

from .app import app

# Importing a module registers its commands, in the order `vprdb --help` lists them.
# isort: off
from . import maps, localize, views, extras  # noqa: E402, F401
# isort: on

__all__ = ["app"]
