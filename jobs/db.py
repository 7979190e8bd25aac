"""Database access for the job store: the engine, transactions, the clock and
run-with-retry. Every other module of the queue (and the database image store)
goes through :class:`Database`; what differs per database lives in
:mod:`jobs.backends`.

Transient errors
----------------
On PostgreSQL a dropped connection or a restarted server raises OperationalError.
:meth:`Database.run` retries such errors with exponential backoff (tenacity) for up
to ``retry_seconds``. ``fn(retrying)`` is told whether this is a retry, so that a
write whose commit may have gone through can look for its own effect first.

The clock
---------
Every time the store writes (created, claimed, lease deadlines, finished) comes
from :meth:`Database.now`, read *inside* the transaction after its write lock is
held: PostgreSQL's ``clock_timestamp()``, SQLite's own ``'now'`` (one clock for
every process on the host). A process whose clock runs ahead therefore cannot
steal a live lease, and a transaction that waited for the lock never writes a
deadline that has already passed. ``clock=`` replaces the database's clock (tests
move a fake one); it is read at the same points.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterator
from datetime import UTC, datetime

import tenacity
from sqlalchemy.engine import Connection

from jobs.backends import backend_for

__all__ = ["Database"]

log = logging.getLogger("brass.store")

# 0.05 s, doubling, at most 2 s between tries.
RETRY_WAIT = tenacity.wait_exponential(multiplier=0.05, max=2.0)


class Database:
    """The job store's database at ``url``. One instance per process (the engine is
    not fork-safe); safe to share between threads."""

    def __init__(
        self,
        url: str,
        *,
        clock: Callable[[], datetime] | None = None,
        retry_seconds: float = 15.0,
    ):
        self.url = url
        self.backend = backend_for(url)
        self.engine = self.backend.create_engine()
        self.clock = clock
        self.retry_seconds = float(retry_seconds)
        self.retry_wait = RETRY_WAIT

    def close(self) -> None:
        self.engine.dispose()

    def run(self, fn: Callable[[bool], object]):
        """``fn(retrying)``, again after a transient error (``retrying`` then True),
        with backoff, while the next try can still start within ``retry_seconds``.
        Other errors, and the last transient one, are raised as they are."""
        retryer = tenacity.Retrying(
            retry=tenacity.retry_if_exception(self.backend.is_transient),
            wait=self.retry_wait,
            stop=tenacity.stop_before_delay(self.retry_seconds),
            before_sleep=_log_retry,
            reraise=True,
        )
        for attempt in retryer:
            with attempt:
                return fn(attempt.retry_state.attempt_number > 1)
        raise AssertionError("unreachable: tenacity either returns or raises")

    @contextlib.contextmanager
    def read(self) -> Iterator[Connection]:
        with self.engine.connect() as conn:
            yield conn

    def write(self):
        """A connection in a transaction that writes (holding SQLite's write lock
        from its first statement); committed on exit."""
        return self.backend.write(self.engine)

    def all(self, stmt) -> list:
        """The rows of a read-only ``stmt``, retried."""

        def read(_):
            with self.read() as conn:
                return conn.execute(stmt).all()

        return self.run(read)

    def now(self, conn: Connection) -> datetime:
        """The database's time now (aware UTC), read on ``conn``. Call it inside the
        transaction, after the locks it needs are held."""
        if self.clock is not None:
            return self.clock()
        value = conn.exec_driver_sql(self.backend.NOW_SQL).scalar_one()
        if isinstance(value, str):  # SQLite: 'YYYY-MM-DD HH:MM:SS.SSS', UTC
            value = datetime.fromisoformat(value)
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def _log_retry(state: tenacity.RetryCallState) -> None:
    exc = state.outcome.exception()
    log.warning(
        "job store: %s; retry %d in %.2f s",
        str(getattr(exc, "orig", None) or exc).strip().splitlines()[0][:200],
        state.attempt_number,
        state.next_action.sleep,
    )
