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

SQLite has no notifications, so the SQLite backend makes its own, for the processes
of one host (a SQLite file cannot be shared further): each idle worker binds a Unix
datagram socket in a directory named after the database file, and a transaction that
makes a job claimable sends one byte to each (:class:`SocketListener`). A small job
then starts within milliseconds instead of after the idle poll.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import socket
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine, make_url

__all__ = [
    "Backend",
    "PgListener",
    "PostgresBackend",
    "SQLiteBackend",
    "SocketListener",
    "backend_for",
]

log = logging.getLogger("brass.store")

_WRITE = "brass_write"
CHANNEL = "brass_jobs"
"""The LISTEN/NOTIFY channel: a job may be claimable now."""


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

    def share_rows(self, stmt: sa.Select) -> sa.Select:
        """``stmt`` selects rows that must not change until this transaction ends."""
        return stmt.with_for_update(read=True)

    def migration_lock(self, conn: Connection) -> None:
        """Called inside the migration transaction, before Alembic runs."""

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

    def share_rows(self, stmt: sa.Select) -> sa.Select:
        return stmt

    def _wake_dir(self) -> Path | None:
        database = self.url.database
        if not database or database == ":memory:" or database.startswith("file:"):
            return None
        # AF_UNIX paths are limited to 108 bytes: a short directory keyed by the file
        key = hashlib.sha256(str(Path(database).resolve()).encode()).hexdigest()[:16]
        return Path(tempfile.gettempdir()) / f"brass-wake-{key}"

    @property
    def notifies(self) -> bool:
        return self._wake_dir() is not None

    _WAKE = "brass_wake"

    @contextlib.contextmanager
    def write(self, engine: Engine) -> Iterator[Connection]:
        with super().write(engine) as conn:
            yield conn
            wake = conn.get_execution_options().get(self._WAKE, False)
        # Wake after the commit: a worker woken inside the transaction would find the
        # write lock held and sleep in SQLite's busy handler (milliseconds at a time)
        if wake:
            SocketListener.wake_all(self._wake_dir())

    def notify_submitted(self, conn: Connection) -> None:
        if self._wake_dir() is not None:
            conn.execution_options(**{self._WAKE: True})

    def listener(self) -> SocketListener | None:
        directory = self._wake_dir()
        return SocketListener(directory) if directory is not None else None


class PostgresBackend(Backend):
    name = "postgresql"
    _MIGRATION_LOCK = 0x62726173  # "bras"

    def create_engine(self) -> Engine:
        # pool_pre_ping: a pooled connection that a restarted server dropped is
        # replaced on checkout instead of failing the next statement.
        return sa.create_engine(
            self.url,
            pool_pre_ping=True,
            pool_size=5,
            max_overflow=20,
            pool_timeout=30,
            connect_args={"connect_timeout": 10, "application_name": _application_name()},
        )

    def migration_lock(self, conn: Connection) -> None:
        conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": self._MIGRATION_LOCK})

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


def _application_name() -> str:
    return f"brass:{socket.gethostname()}:{os.getpid()}"[:63]


class PgListener:
    """``LISTEN brass_jobs`` on a dedicated autocommit psycopg connection.

    :meth:`wait` returns True when a notification arrived (or the connection was just
    (re)opened, when one may have been missed), False after ``timeout`` seconds of
    silence. A lost connection is reopened on a later call, at most once a second;
    meanwhile :meth:`wait` just sleeps, so a worker falls back to polling.
    """

    RECONNECT_SECONDS = 1.0

    def __init__(self, conninfo: str):
        self.conninfo = conninfo
        self._conn = None
        self._retry_at = 0.0

    def _connect(self) -> bool:
        import psycopg

        if time.monotonic() < self._retry_at:
            return False
        try:
            conn = psycopg.connect(
                self.conninfo,
                autocommit=True,
                connect_timeout=5,
                application_name=_application_name() + ":listen",
            )
            conn.execute(f"LISTEN {CHANNEL}")
        except psycopg.Error as exc:
            self._retry_at = time.monotonic() + self.RECONNECT_SECONDS
            log.warning("LISTEN %s: cannot connect (%s); polling meanwhile", CHANNEL, exc)
            return False
        self._conn = conn
        return True

    def wait(self, timeout: float) -> bool:
        import psycopg

        if self._conn is None:
            if self._connect():
                return True  # notifications sent while we were away are lost: look now
            time.sleep(timeout)
            return False
        try:
            # (The generator holds the connection's lock until it is closed: never
            # nest a second notifies() inside it.)
            notified = bool(list(self._conn.notifies(timeout=timeout, stop_after=1)))
            if notified:
                # Several submissions wake us once: drain what is already here.
                list(self._conn.notifies(timeout=0.001))
            return notified
        except psycopg.Error as exc:
            log.warning("LISTEN %s: connection lost (%s)", CHANNEL, exc)
            self.close()
            self._retry_at = time.monotonic() + self.RECONNECT_SECONDS
            return True

    def close(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(Exception):
                self._conn.close()
            self._conn = None


class SocketListener:
    """Wake-ups between the processes of one host: a Unix datagram socket per idle
    worker in ``directory``; :meth:`wake_all` sends each one byte.

    :meth:`wait` returns True when woken, False after ``timeout`` seconds. A socket
    left by a killed process refuses the byte and is removed by the next sender.
    """

    def __init__(self, directory: Path):
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        self.path = directory / f"{os.getpid()}-{uuid.uuid4().hex[:8]}.sock"
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(str(self.path))

    @staticmethod
    def wake_all(directory: Path) -> None:
        try:
            paths = list(directory.glob("*.sock"))
        except OSError:
            return
        if not paths:
            return
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.setblocking(False)
            for path in paths:
                try:
                    s.sendto(b"!", str(path))
                except (ConnectionRefusedError, FileNotFoundError):
                    with contextlib.suppress(OSError):
                        path.unlink()  # its process is gone
                except OSError:
                    pass  # a full queue: that worker is awake already

    def wait(self, timeout: float) -> bool:
        self._sock.settimeout(max(timeout, 0.0001))
        try:
            self._sock.recv(64)
        except TimeoutError:
            return False
        # Several submissions wake us once: drain what is already here
        self._sock.setblocking(False)
        with contextlib.suppress(BlockingIOError):
            while self._sock.recv(64):
                pass
        return True

    def close(self) -> None:
        self._sock.close()
        with contextlib.suppress(OSError):
            self.path.unlink()
        with contextlib.suppress(OSError):
            self.path.parent.rmdir()  # the last listener out tidies up


def backend_for(url: str) -> Backend:
    name = make_url(url).get_backend_name()
    if name == "sqlite":
        return SQLiteBackend(url)
    if name == "postgresql":
        return PostgresBackend(url)
    raise ValueError(f"unsupported job store URL {url!r}: use sqlite:///path (or postgresql://)")
