"""Opening a worker's job store and image store, waiting out a host that is not ready.

A worker started beside a PostgreSQL that is starting or restarting, or before its
data volume is mounted, waits and tries again (no job claimed meanwhile) instead of
exiting; a ``stop`` event set meanwhile ends the wait.
"""

from __future__ import annotations

import logging
import time

from sqlalchemy.exc import SQLAlchemyError

from jobs.images import ImageStore, open_image_store
from jobs.store import JobStore

__all__ = ["open_images", "open_store"]

log = logging.getLogger("brass.worker")


def open_images(
    store: JobStore, data_dir: str, stop=None, *, cache_puts: bool = True
) -> ImageStore | None:
    """``open_image_store``, waiting (no job claimed) while the data directory cannot
    be written (a volume not mounted yet, a file in the way): a storage fault is the
    host's, so the worker waits instead of exiting. None if ``stop`` was set."""
    return _keep_trying(
        "the image store", lambda: open_image_store(store, data_dir, cache_puts=cache_puts), OSError, stop,
        first=1.0, cap=30.0,
    )  # fmt: skip


def open_store(database_url: str, stop=None, wait_seconds: float = 120.0) -> JobStore | None:
    """Open (and migrate) the job store, waiting up to ``wait_seconds`` for a database
    that is not up yet. None if ``stop`` was set meanwhile."""
    return _keep_trying(
        "the job store", lambda: JobStore(database_url), SQLAlchemyError, stop,
        first=0.5, cap=5.0, wait_seconds=wait_seconds,
    )  # fmt: skip


def _keep_trying(what, open_fn, errors, stop, *, first, cap, wait_seconds=None):
    """``open_fn()``, again after ``errors`` with a doubling delay (``first`` up to
    ``cap`` s), for up to ``wait_seconds`` (None: forever; then the error is raised).
    None if ``stop`` (an event) was set meanwhile."""
    deadline = None if wait_seconds is None else time.monotonic() + wait_seconds
    delay = first
    while True:
        try:
            return open_fn()
        except errors as exc:
            if deadline is not None and time.monotonic() + delay > deadline:
                raise
            log.warning("cannot open %s (%s); again in %.1f s", what, exc, delay)
            if stop is not None and stop.wait(delay):
                return None
            if stop is None:
                time.sleep(delay)
            delay = min(delay * 2, cap)
