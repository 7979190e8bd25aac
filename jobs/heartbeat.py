"""A running job's lease, kept alive from a thread while its tiles render.

The render itself runs in the worker's main thread and blocks in OpenCL waits for as
long as a tile takes (pyopencl releases the GIL there, so this thread runs
meanwhile). :class:`LeaseKeeper` is a daemon thread per claimed job that, every
``check_seconds``:

* writes a heartbeat (progress, and the lease extended by ``lease_seconds``) when
  the progress changed since the last write, or a third of the lease has passed;
  a new live preview (:attr:`LeaseKeeper.preview`, :mod:`jobs.preview`) goes with
  it once ``preview_seconds`` have passed since the last one written;
* otherwise reads whether the attempt still owns the job (a cheap read).

A refused heartbeat or a failed ownership check (the job was cancelled, or taken up
again by another attempt) sets :attr:`LeaseKeeper.lost` and ends the thread: the
render stops at its next tile and writes nothing. A store error (the database is
unreachable for now) is logged and the thread goes on: the lease decides, and the
worker's final write is fenced anyway.

The thread uses the worker's :class:`jobs.store.JobStore`; its engine's pool hands
each thread a connection of its own (SQLite file, PostgreSQL). An in-memory SQLite
keeps one connection per thread and so cannot be shared: not supported here.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from jobs.store import JobStore

__all__ = ["LeaseKeeper"]

log = logging.getLogger("brass.worker")


class LeaseKeeper:
    """Keep ``attempt``'s lease on ``job_id`` from a thread; use as a context manager.

    ``on_write(monotonic_time)`` is called after each heartbeat write that the store
    accepted (the worker's registry row was refreshed with it)."""

    def __init__(
        self,
        store: JobStore,
        job_id: str,
        attempt: int,
        *,
        lease_seconds: float,
        check_seconds: float,
        on_write: Callable[[float], None] | None = None,
        preview_seconds: float = 1.0,
    ):
        if check_seconds <= 0 or check_seconds > lease_seconds / 3:
            raise ValueError(
                f"check_seconds must be in (0, lease_seconds / 3], got {check_seconds} "
                f"with lease_seconds={lease_seconds}"
            )
        self.store = store
        self.job_id = job_id
        self.attempt = attempt
        self.lease_seconds = float(lease_seconds)
        self.check_seconds = float(check_seconds)
        self.on_write = on_write
        self.progress = 0.0  # set by the render thread; a float store is atomic
        self.preview: bytes | None = None  # likewise: the newest preview blob
        self.preview_seconds = float(preview_seconds)
        self.lost = threading.Event()
        self.writes = 0  # heartbeats the store accepted
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, name=f"lease-{job_id[:8]}-{attempt}", daemon=True
        )

    def __enter__(self) -> LeaseKeeper:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        """End the thread and wait for it (at most one store call in flight)."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join()

    def _run(self) -> None:
        last_write = last_preview = time.monotonic()  # the claim itself set the lease
        written, shown = self.progress, None
        while not self._stop.wait(self.check_seconds):
            now = time.monotonic()
            progress, preview = self.progress, self.preview
            if preview is shown or now - last_preview < self.preview_seconds:
                preview = None
            try:
                if progress != written or now - last_write >= self.lease_seconds / 3:
                    owned = self.store.heartbeat(
                        self.job_id,
                        self.attempt,
                        progress=progress,
                        lease_seconds=self.lease_seconds,
                        preview=preview,
                    )
                    if owned:
                        last_write, written = now, progress
                        if preview is not None:
                            last_preview, shown = now, preview
                        self.writes += 1
                        if self.on_write is not None:
                            self.on_write(now)
                else:
                    owned = self.store.owns(self.job_id, self.attempt)
            except Exception as exc:  # unreachable store: keep going, the lease decides
                log.warning("heartbeat for job %s failed: %s", self.job_id, exc)
                continue
            if not owned:
                log.info("job %s attempt %d: no longer ours", self.job_id, self.attempt)
                self.lost.set()
                return
