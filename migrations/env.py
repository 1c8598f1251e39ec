"""Alembic environment: runs on the connection vprdb hands over (`vprdb.store.migrate`).

Without one (the plain `alembic` command with `sqlalchemy.url` set), it opens its own.
"""

from alembic import context
from sqlalchemy import create_engine
from sqlalchemy.pool import NullPool

import vprdb.store.migrate  # noqa: F401  (registers the DuckDB Alembic impl)

config = context.config


def run_migrations_offline() -> None:
    context.configure(url=config.get_main_option("sqlalchemy.url"), literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        context.configure(connection=connection)
        with context.begin_transaction():
            context.run_migrations()
        return
    engine = create_engine(config.get_main_option("sqlalchemy.url"), poolclass=NullPool)
    with engine.connect() as connection:
        context.configure(connection=connection)
        with context.begin_transaction():
            context.run_migrations()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
