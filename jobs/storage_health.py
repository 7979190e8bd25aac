"""A worker's view of its image storage: healthy, or faulty with a probe due.

A storage fault (:func:`jobs.storage.is_storage_error`) is the host's, not the job's:
the worker hands the job back and claims nothing until its storage passes a probe
(:func:`jobs.storage.storage_problem`) again. Probes come no more often than the
back-off allows: ``base_seconds``, doubling with each failed probe, up to
``max_seconds``. Each change of state is reported once (the worker's registry row).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable

from jobs.storage import storage_problem

__all__ = ["StorageHealth"]

log = logging.getLogger("brass.worker")


class StorageHealth:
    def __init__(
        self,
        directories: Callable[[], Iterable[str]],
        report: Callable[[str | None], None],
        *,
        base_seconds: float,
        max_seconds: float,
        name: str,
    ):
        """``directories()``: what to probe; ``report(problem)``: record a change of
        state (None: writable again); ``name``: the worker, for the log."""
        self._directories = directories
        self._report = report
        self.base_seconds = float(base_seconds)
        self.max_seconds = float(max_seconds)
        self._name = name
        self.problem: str | None = None  # set while storage is faulty
        self._faults = 0  # probes failed in a row
        self._next_probe = 0.0

    def fault(self, problem: str) -> None:
        """A write just failed with ``problem``: probe again after ``base_seconds``."""
        self._faults = 0
        self._set(problem)

    def ok(self) -> bool:
        """True unless the storage was faulty and still fails its probe (looked at no
        more often than the back-off allows)."""
        if self.problem is None:
            return True
        if time.monotonic() < self._next_probe:
            return False
        self._set(storage_problem(self._directories()))
        return self.problem is None

    def _set(self, problem: str | None) -> None:
        if problem is not None:
            delay = self.base_seconds * 2.0 ** min(self._faults, 30)
            self._next_probe = time.monotonic() + min(delay, self.max_seconds)
            self._faults += 1
        if problem != self.problem:
            self._report(problem)
            self.problem = problem
            if problem is None:
                log.info("worker %s: storage writable again", self._name)
                self._faults = 0
