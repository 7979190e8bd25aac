"""Everything the job store does differently per database, in one place.

:class:`JobStore` speaks portable SQLAlchemy Core and asks its backend for the rest:
how to open the engine, how to begin a transaction that writes, how to lock the
rows a claim or a reap is about to change, and how to serialise migrations.

* SQLite (``sqlite:///path``): WAL journal, a busy timeout, foreign keys on, and
  every write transaction opened with ``BEGIN IMMEDIATE``. SQLite has one writer at
  a time; taking the write lock up front means a transaction never reads a snapshot
  it then cannot upgrade (WAL answers that with SQLITE_BUSY at once, whatever the
  busy timeout), so a claim's read-then-update is serialised across processes.
* PostgreSQL (``postgresql+psycopg://``): ordinary READ COMMITTED transactions;
  claims lock their candidate row with ``SELECT ... FOR UPDATE SKIP LOCKED`` so that
  workers never wait on each other, and migrations take an advisory lock. A
  transaction that makes a job claimable (submit, release, a reaped lease) sends
  ``NOTIFY brass_jobs``; idle workers ``LISTEN`` on a connection of their own
  (:class:`PgListener`) and wake at once instead of polling. Connection failures
  (a restarted server, a dropped connection) are *transient*: the store retries
  them (:meth:`Backend.is_transient`).

SQLite has no notifications, so the SQLite backend makes its own for the processes
of one host (:class:`jobs.wakeups.SocketListener`). Both backends name their clock
(:attr:`Backend.NOW_SQL`, read by :meth:`jobs.db.Database.now` inside a transaction).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import sqlite3
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine, make_url

from jobs.wakeups import CHANNEL, PgListener, SocketListener, application_name

__all__ = [
    "Backend",
    "PgListener",
    "PostgresBackend",
    "SQLiteBackend",
    "SocketListener",
    "backend_for",
]

_WRITE = "brass_write"
WAKE_ALSO = "brass_wake_also"
"""SQLite: an execution option of a write transaction, the wake-up directories whose
listeners are woken once it commits (jobs.events wakes the SSE streams so)."""


class Backend:
    """The portable defaults (what PostgreSQL needs, mostly)."""

    name = "generic"
    NOW_SQL = "SELECT clock_timestamp()"
    """The database's time at this moment (not the transaction's start)."""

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

    def share_rows(self, stmt: sa.Select) -> sa.Select:
        """``stmt`` selects rows that must not change until this transaction ends."""
        return stmt.with_for_update(read=True)

    def migration_lock(self, conn: Connection) -> None:
        """Called inside the migration transaction, before Alembic runs."""

    def submit_lock(self, conn: Connection) -> None:
        """Serialise submissions that check the queue depth (called first in the
        transaction): the count and the insert become one step."""

    def notify_submitted(self, conn: Connection) -> None:
        """Called in a transaction that made a job claimable (submit, release, reap)."""

    def listener(self) -> PgListener | SocketListener | None:
        """What an idle worker waits on for :meth:`notify_submitted`; None: poll."""
        return None

    @property
    def notifies(self) -> bool:
        """Does :meth:`listener` give wake-ups (else an idle worker must poll)?"""
        return False

    def is_transient(self, exc: BaseException) -> bool:
        """Is ``exc`` (a SQLAlchemy error) worth retrying: a lost or refused connection."""
        return isinstance(exc, sa.exc.DBAPIError) and bool(exc.connection_invalidated)


def _use_wal(cur, timeout_seconds: float) -> None:
    """Put the database file in WAL mode (persistent: a file already in it is left).

    Switching needs an exclusive lock, for which SQLite does not always wait on its
    busy handler: processes opening a new file together (``brass serve --workers N``)
    can get "database is locked" at once, so the switch is retried up to the busy
    timeout."""
    if cur.execute("PRAGMA journal_mode").fetchone()[0].lower() == "wal":
        return
    deadline = time.monotonic() + timeout_seconds
    while True:
        try:
            cur.execute("PRAGMA journal_mode = WAL")
            return
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.02)


class SQLiteBackend(Backend):
    name = "sqlite"
    busy_timeout_ms = 30_000
    # SQLite's own clock (the host's), to the millisecond, as UTC text.
    NOW_SQL = "SELECT strftime('%Y-%m-%d %H:%M:%f', 'now')"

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
            _use_wal(cur, timeout / 1000)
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

    def share_rows(self, stmt: sa.Select) -> sa.Select:
        return stmt

    def _wake_dir(self) -> Path | None:
        database = self.url.database
        if not database or database == ":memory:" or database.startswith("file:"):
            return None
        # AF_UNIX paths are limited to 108 bytes: a short directory keyed by the file
        # and the user (it must be this user's own: see jobs.wakeups.private_dir)
        key = hashlib.sha256(str(Path(database).resolve()).encode()).hexdigest()[:16]
        return Path(tempfile.gettempdir()) / f"brass-wake-{os.getuid()}-{key}"

    @property
    def notifies(self) -> bool:
        return self._wake_dir() is not None

    _WAKE = "brass_wake"

    @contextlib.contextmanager
    def write(self, engine: Engine) -> Iterator[Connection]:
        with super().write(engine) as conn:
            yield conn
            wake = conn.get_execution_options().get(self._WAKE, False)
            wake_also = conn.get_execution_options().get(WAKE_ALSO, ())
        # Wake after the commit: a worker woken inside the transaction would find the
        # write lock held and sleep in SQLite's busy handler (milliseconds at a time)
        if wake:
            SocketListener.wake_all(self._wake_dir())
        for directory in wake_also:  # events: jobs.events.emit
            SocketListener.wake_all(directory)

    def notify_submitted(self, conn: Connection) -> None:
        if self._wake_dir() is not None:
            conn.execution_options(**{self._WAKE: True})

    def listener(self) -> SocketListener | None:
        directory = self._wake_dir()
        return SocketListener(directory) if directory is not None else None


class PostgresBackend(Backend):
    name = "postgresql"
    _MIGRATION_LOCK = 0x62726173  # "bras"
    _SUBMIT_LOCK = 0x62727371  # "brsq"

    def create_engine(self) -> Engine:
        # pool_pre_ping: a pooled connection that a restarted server dropped is
        # replaced on checkout instead of failing the next statement.
        return sa.create_engine(
            self.url,
            pool_pre_ping=True,
            pool_size=5,
            max_overflow=20,
            pool_timeout=30,
            connect_args={"connect_timeout": 10, "application_name": application_name()},
        )

    def migration_lock(self, conn: Connection) -> None:
        conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": self._MIGRATION_LOCK})

    def submit_lock(self, conn: Connection) -> None:
        conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": self._SUBMIT_LOCK})

    def notify_submitted(self, conn: Connection) -> None:
        # Delivered at commit; several in one transaction are folded into one.
        conn.execute(sa.text("SELECT pg_notify(:channel, '')"), {"channel": CHANNEL})

    def listener(self) -> PgListener:
        return PgListener(self.conninfo())

    @property
    def notifies(self) -> bool:
        return True

    def conninfo(self) -> str:
        """The URL as libpq (psycopg) takes it: ``postgresql://user@host:port/db?...``."""
        return self.url.set(drivername="postgresql").render_as_string(hide_password=False)

    def is_transient(self, exc: BaseException) -> bool:
        if super().is_transient(exc):
            return True
        # psycopg's OperationalError: connection refused or lost, the server shutting
        # down or starting up, a deadlock or serialisation failure (all worth a retry).
        return isinstance(exc, sa.exc.OperationalError)


def backend_for(url: str) -> Backend:
    name = make_url(url).get_backend_name()
    if name == "sqlite":
        return SQLiteBackend(url)
    if name == "postgresql":
        return PostgresBackend(url)
    raise ValueError(f"unsupported job store URL {url!r}: use sqlite:///path (or postgresql://)")
