"""The durable job store: the job table is the queue.

:class:`JobStore` is a thin facade (as rq's ``Queue``) over modules of one concern
each, all on one :class:`jobs.db.Database` (the engine, transactions, the clock and
run-with-retry):

* :mod:`jobs.queue` — submit, get, list, cancel, counts (the API side);
* :mod:`jobs.leases` — claims, leases and fencing, reaping, the claims log (the
  worker side);
* :mod:`jobs.registry` — the worker registry;
* :mod:`jobs.wakeups` — waking idle workers (LISTEN/NOTIFY, wake-up sockets);
* :mod:`jobs.housekeeping` — image expiry, the image sweep and job retention;
* :mod:`jobs.migrate` — the Alembic plumbing, run from the constructor.

Each method keeps the contract its module's docstring states; what differs per
database lives in :mod:`jobs.backends`. Times are timezone-aware UTC, from the
database's clock (``clock=`` replaces it, for tests).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from datetime import datetime

from jobs import housekeeping, migrate
from jobs.db import Database
from jobs.leases import Leases
from jobs.queue import JobQueue
from jobs.registry import Registry
from jobs.wakeups import Wakeups

__all__ = ["JobStore"]


def _forward(part: str, cls: type, name: str):
    """A JobStore method that calls ``self.<part>.<name>`` (same doc, same signature)."""
    target = getattr(cls, name)

    @functools.wraps(target)
    def method(self, *args, **kwargs):
        return getattr(getattr(self, part), name)(*args, **kwargs)

    return method


class JobStore:
    """The job store and queue over ``url`` (``sqlite:///path/jobs.db`` or
    ``postgresql+psycopg://...``). Safe to use from several processes and threads at
    once; one instance per process (the engine is not fork-safe)."""

    def __init__(
        self,
        url: str,
        *,
        migrate: bool = True,
        clock: Callable[[], datetime] | None = None,
        retry_seconds: float = 15.0,
    ):
        self.db = Database(url, clock=clock, retry_seconds=retry_seconds)
        self.url = url
        self.backend = self.db.backend
        self.engine = self.db.engine
        self.queue = JobQueue(self.db)
        self.leases = Leases(self.db)
        self.registry = Registry(self.db)
        self.wakeups = Wakeups(self.db.backend)
        if migrate:
            self.migrate()

    def migrate(self) -> None:
        """``alembic upgrade head`` (see :func:`jobs.migrate.migrate`)."""
        migrate.migrate(self.db)

    def run_alembic(self, cmd: Callable[..., object], *args, skip_at_head: bool = False) -> None:
        """An Alembic ``command`` on this database (see :func:`jobs.migrate.run_alembic`)."""
        migrate.run_alembic(self.db, cmd, *args, skip_at_head=skip_at_head)

    def close(self) -> None:
        self.wakeups.close()
        self.db.close()

    def __enter__(self) -> JobStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def now(self) -> datetime:
        """The store's clock now (the database's, or the ``clock`` given)."""
        with self.db.read() as conn:
            return self.db.now(conn)

    def expire_images(self, older_than_seconds: float) -> list[str]:
        """See :func:`jobs.housekeeping.expire_images`."""
        return housekeeping.expire_images(self.db, older_than_seconds)

    def prune_jobs(self, older_than_seconds: float, *, limit: int = 500) -> list[str]:
        """See :func:`jobs.housekeeping.prune_jobs`."""
        return housekeeping.prune_jobs(self.db, older_than_seconds, limit=limit)

    def drop_scenes(self, older_than_seconds: float, *, limit: int = 500) -> int:
        """See :func:`jobs.housekeeping.drop_scenes`."""
        return housekeeping.drop_scenes(self.db, older_than_seconds, limit=limit)

    @property
    def notifies(self) -> bool:
        """Does :meth:`wait_for_work` wake on new work (else an idle worker must poll)?"""
        return self.wakeups.notifies

    # the API side
    submit = _forward("queue", JobQueue, "submit")
    get = _forward("queue", JobQueue, "get")
    list = _forward("queue", JobQueue, "list")
    cancel = _forward("queue", JobQueue, "cancel")
    frames = _forward("queue", JobQueue, "frames")
    previews = _forward("queue", JobQueue, "previews")
    queue_depth = _forward("queue", JobQueue, "queue_depth")
    counts = _forward("queue", JobQueue, "counts")
    set_priority = _forward("queue", JobQueue, "set_priority")  # farm controls
    retry = _forward("queue", JobQueue, "retry")
    # the worker side
    claim = _forward("leases", Leases, "claim")
    owns = _forward("leases", Leases, "owns")
    heartbeat = _forward("leases", Leases, "heartbeat")
    complete = _forward("leases", Leases, "complete")
    fail = _forward("leases", Leases, "fail")
    release = _forward("leases", Leases, "release")
    defer = _forward("leases", Leases, "defer")
    reap_expired = _forward("leases", Leases, "reap_expired")
    claims = _forward("leases", Leases, "claims")
    wait_for_work = _forward("wakeups", Wakeups, "wait_for_work")
    # the worker registry
    register_worker = _forward("registry", Registry, "register_worker")
    worker_heartbeat = _forward("registry", Registry, "worker_heartbeat")
    worker_stopped = _forward("registry", Registry, "worker_stopped")
    worker_problem = _forward("registry", Registry, "worker_problem")
    workers = _forward("registry", Registry, "workers")
    forget_workers = _forward("registry", Registry, "forget_workers")
    live_tags = _forward("registry", Registry, "live_tags")
