"""Alembic environment for the job store.

JobStore runs the migrations itself (``JobStore(url, migrate=True)``): it opens a
write transaction, takes the backend's migration lock and hands that connection in
``config.attributes["connection"]``, so that concurrent processes starting on a new
database migrate it once, one after the other. The ``alembic`` command line works
too (``alembic -c jobs/migrations/alembic.ini -x url=sqlite:///data/jobs.db upgrade
head``).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import context

from jobs.schema import metadata

config = context.config


def run_migrations() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    url = context.get_x_argument(as_dictionary=True).get("url") or config.get_main_option(
        "sqlalchemy.url"
    )
    if not url:
        raise RuntimeError("no database: pass -x url=... or set sqlalchemy.url")
    from jobs.backends import backend_for

    engine = backend_for(url).create_engine()
    try:
        with engine.connect() as conn:
            _run(conn)
            conn.commit()
    finally:
        engine.dispose()


def _run(connection: sa.Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=metadata,
        # SQLite alters tables by copying them; batch mode lets later migrations
        # use op.batch_alter_table on both backends.
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


if context.is_offline_mode():
    raise RuntimeError("offline (--sql) migrations are not supported for the job store")
run_migrations()
