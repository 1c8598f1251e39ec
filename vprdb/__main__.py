"""`python -m vprdb` is the `vprdb` command."""

import sys

try:
    from .cli import app
except KeyboardInterrupt:  # Ctrl-C while the command still loads
    sys.exit(130)

app()
