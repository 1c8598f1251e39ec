"""PostgreSQL for the tests: a pytest plugin (`pytest_plugins = ["pgserver"]` in a test module).

`pg_url` names a server: VPRDB_TEST_PG_URL when set, else a throwaway PostgreSQL 15 started here from
Debian's binaries (a temporary data directory, a free loopback port, the socket in /tmp) and stopped
at the end of the session; without either the PostgreSQL tests skip, saying why. `pg_database` is a
fresh, empty database per test, dropped afterwards. `private_pg` is a server of one test's own, for
tests that stop it on purpose.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import sqlalchemy as sa

PG_BIN = Path(os.environ.get("VPRDB_PG_BIN", "/usr/lib/postgresql/15/bin"))
ENV_URL = "VPRDB_TEST_PG_URL"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def have_binaries() -> bool:
    return (PG_BIN / "initdb").is_file() and (PG_BIN / "pg_ctl").is_file()


class PgServer:
    """A private PostgreSQL server in a temporary directory; trust auth on loopback only."""

    def __init__(self) -> None:
        self.root = Path(tempfile.mkdtemp(prefix="vprdb-pg-", dir="/tmp"))
        self.data = self.root / "data"
        self.port = _free_port()
        self._as_postgres = os.geteuid() == 0  # initdb refuses to run as root
        if self._as_postgres:
            shutil.chown(self.root, "postgres", "postgres")
        self._run(
            PG_BIN / "initdb", "-D", self.data, "-U", "postgres", "--auth=trust", "-E", "UTF8", "--no-sync"
        )

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def _run(self, *args) -> None:
        cmd = [str(a) for a in args]
        if self._as_postgres:
            cmd = ["runuser", "-u", "postgres", "--", *cmd]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()}")

    def start(self) -> PgServer:
        options = (
            f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=50"
        )
        self._run(PG_BIN / "pg_ctl", "-D", self.data, "-l", self.root / "log", "-w", "start", "-o", options)
        return self

    def create_database(self) -> str:
        return create_database(self.url)

    def stop(self, mode: str = "fast") -> None:
        self._run(PG_BIN / "pg_ctl", "-D", self.data, "-w", "stop", "-m", mode)

    def remove(self) -> None:
        with contextlib.suppress(RuntimeError):  # already stopped
            self.stop("immediate")
        shutil.rmtree(self.root, ignore_errors=True)


@pytest.fixture(scope="session")
def pg_url() -> Iterator[str]:
    """An admin URL of a PostgreSQL server for this session (see the module docstring)."""
    if os.environ.get(ENV_URL):
        yield os.environ[ENV_URL]
        return
    if not have_binaries():
        pytest.skip(f"PostgreSQL half: no server ({ENV_URL} unset and no binaries in {PG_BIN})")
    server = PgServer().start()
    try:
        yield server.url
    finally:
        server.remove()


def create_database(admin_url: str) -> str:
    """A new empty database on the server of `admin_url`; its URL (password kept)."""
    name = f"vprdb_test_{uuid.uuid4().hex[:12]}"
    admin = sa.create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
    admin.dispose()
    return sa.make_url(admin_url).set(database=name).render_as_string(hide_password=False)


def drop_database(admin_url: str, url: str) -> None:
    admin = sa.create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{sa.make_url(url).database}" WITH (FORCE)'))
    admin.dispose()


@pytest.fixture
def pg_database(pg_url) -> Iterator[str]:
    """A fresh, empty PostgreSQL database for one test, dropped afterwards."""
    url = create_database(pg_url)
    yield url
    drop_database(pg_url, url)


@pytest.fixture
def private_pg() -> Iterator[PgServer]:
    """A started server of this test's own, for tests that stop and restart it (never the shared one)."""
    if not have_binaries():
        pytest.skip(f"needs the PostgreSQL binaries in {PG_BIN} to run a private server")
    server = PgServer().start()
    yield server
    server.remove()
