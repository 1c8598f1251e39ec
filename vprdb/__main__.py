"""`python -m vprdb` is the `vprdb` command."""

from .cli import app

app()
