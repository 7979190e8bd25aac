"""Everything the job store does differently per database, in one place.

:class:`JobStore` speaks portable SQLAlchemy Core and asks its backend for the rest:
how to open the engine, how to begin a transaction that writes, how to lock the
rows a claim or a reap is about to change, and how to serialise migrations.

* SQLite (``sqlite:///path``): WAL journal, a busy timeout, foreign keys on, and
  every write transaction opened with ``BEGIN IMMEDIATE``. SQLite has one writer at
  a time; taking the write lock up front means a transaction never reads a snapshot
  it then cannot upgrade (WAL answers that with SQLITE_BUSY at once, whatever the
  busy timeout), so a claim's read-then-update is serialised across processes.
* PostgreSQL (``postgresql+psycopg://``, a later issue): ordinary transactions;
  claims lock their candidate row with ``SELECT ... FOR UPDATE SKIP LOCKED`` so that
  workers never wait on each other, and migrations take an advisory lock. Waking
  idle workers with LISTEN/NOTIFY would go in :meth:`Backend.notify_submitted`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine, make_url

__all__ = ["Backend", "PostgresBackend", "SQLiteBackend", "backend_for"]

_WRITE = "brass_write"


class Backend:
    """The portable defaults (what PostgreSQL needs, mostly)."""

    name = "generic"

    def __init__(self, url: str):
        self.url = make_url(url)

    def create_engine(self) -> Engine:
        return sa.create_engine(self.url, pool_pre_ping=True)

    @contextlib.contextmanager
    def write(self, engine: Engine) -> Iterator[Connection]:
        """A connection inside a transaction that will write; committed on exit."""
        with engine.connect() as conn:
            conn.execution_options(**{_WRITE: True})
            with conn.begin():
                yield conn

    def lock_rows(self, stmt: sa.Select) -> sa.Select:
        """``stmt`` selects rows this transaction is about to update; lock them."""
        return stmt.with_for_update(skip_locked=True)

    def migration_lock(self, conn: Connection) -> None:
        """Called inside the migration transaction, before Alembic runs."""

    def notify_submitted(self, conn: Connection) -> None:
        """Called in the transaction that queued a job (LISTEN/NOTIFY hook; no-op)."""


class SQLiteBackend(Backend):
    name = "sqlite"
    busy_timeout_ms = 30_000

    def create_engine(self) -> Engine:
        database = self.url.database
        if database and database != ":memory:" and not database.startswith("file:"):
            Path(database).parent.mkdir(parents=True, exist_ok=True)
        engine = sa.create_engine(
            self.url,
            connect_args={"timeout": self.busy_timeout_ms / 1000, "check_same_thread": False},
        )
        timeout = self.busy_timeout_ms

        @sa.event.listens_for(engine, "connect")
        def _on_connect(dbapi_conn, _record):
            # Let SQLAlchemy's "begin" event below emit BEGIN, not the driver.
            dbapi_conn.isolation_level = None
            cur = dbapi_conn.cursor()
            cur.execute(f"PRAGMA busy_timeout = {int(timeout)}")
            cur.execute("PRAGMA journal_mode = WAL")
            # FULL: a commit (an accepted job, a finished one) survives power loss too.
            cur.execute("PRAGMA synchronous = FULL")
            cur.execute("PRAGMA foreign_keys = ON")
            cur.close()

        @sa.event.listens_for(engine, "begin")
        def _on_begin(conn):
            immediate = conn.get_execution_options().get(_WRITE, False)
            conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

        return engine

    def lock_rows(self, stmt: sa.Select) -> sa.Select:
        return stmt  # BEGIN IMMEDIATE already holds the database's write lock


class PostgresBackend(Backend):
    name = "postgresql"
    _MIGRATION_LOCK = 0x62726173  # "bras"

    def migration_lock(self, conn: Connection) -> None:
        conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": self._MIGRATION_LOCK})


def backend_for(url: str) -> Backend:
    name = make_url(url).get_backend_name()
    if name == "sqlite":
        return SQLiteBackend(url)
    if name == "postgresql":
        return PostgresBackend(url)
    raise ValueError(f"unsupported job store URL {url!r}: use sqlite:///path (or postgresql://)")
