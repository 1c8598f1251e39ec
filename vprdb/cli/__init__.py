"""The `vprdb` command line: each command parses, calls one library function, prints.

Human output (rich) goes to stderr; machine output (JSON lines) to stdout, so `vprdb query ... | jq` works.
Commands live by what they act on: `maps` (make, fill, inspect, maintain), `localize` (query, eval),
`views` (serve, render), `extras` (models, demo).
"""

import os
import sys
import threading

from .interrupts import on_ctrl_c


def _interrupted_while_loading(signum, frame) -> None:
    os._exit(130)  # Ctrl-C before the command began: nothing was started, nothing to clean up


# Run as the `vprdb` command, Ctrl-C while the modules below load would end in a KeyboardInterrupt
# traceback; the command's own handling takes over once it starts (VprdbGroup.main).
if threading.current_thread() is threading.main_thread() and (
    os.path.basename(sys.argv[0]) == "vprdb" or sys.argv[0].endswith(os.path.join("vprdb", "__main__.py"))
):
    on_ctrl_c(_interrupted_while_loading)

from .app import app  # noqa: E402

# Importing a module registers its commands, in the order `vprdb --help` lists them.
# isort: off
from . import maps, localize, views, extras  # noqa: E402, F401
# isort: on

__all__ = ["app"]
