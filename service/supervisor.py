"""The worker supervisor of ``brass serve``: N local ``brass worker`` processes.

This is the embedded default of one machine (one command starts the API and its
workers). Deployments beyond one machine run ``brass serve --workers 0`` and
``brass worker`` under compose or systemd, which restart them instead.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time

log = logging.getLogger("brass.serve")

__all__ = ["WorkerPool"]


class WorkerPool:
    """N ``brass worker`` processes beside the API; restarts one that dies.

    Each worker gets our resolved settings through its environment
    (:meth:`Settings.worker_environment`): flags given to ``brass serve`` reach it,
    and the database URL with its password is not on its command line, where ``ps``
    shows it to every user. Each worker is told our pid and stops (handing its job
    back) if we disappear, so a ``brass serve`` killed with SIGKILL leaves no orphan
    rendering on. A worker that exits is restarted after a back-off that grows with
    its consecutive failures (``RESTART_DELAY``).
    """

    RESTART_DELAY = (1.0, 2.0, 5.0, 10.0, 30.0)
    RELEASE_SECONDS = 15.0
    STABLE_SECONDS = 60.0
    """A worker that ran this long before it exited starts the back-off afresh."""

    def __init__(self, settings, count: int):
        self.settings = settings
        self.count = count
        self.procs: list[subprocess.Popen | None] = [None] * count
        self._failures = [0] * count
        self._started = [0.0] * count
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._monitor: threading.Thread | None = None

    def _command(self) -> list[str]:
        return [sys.executable, "-m", "service", "worker", "--parent-pid", str(os.getpid())]

    def _environment(self) -> dict[str, str]:
        return {**os.environ, **self.settings.worker_environment()}

    def _spawn(self, i: int) -> None:
        # A session of its own: a Ctrl-C at the terminal reaches serve, which stops
        # the workers in order, not every worker at once.
        proc = subprocess.Popen(self._command(), env=self._environment(), start_new_session=True)
        self.procs[i] = proc
        self._started[i] = time.monotonic()
        log.info("started worker %d (pid %d)", i, proc.pid)

    def start(self) -> None:
        with self._lock:
            for i in range(self.count):
                self._spawn(i)
        self._monitor = threading.Thread(target=self._watch, name="brass-workers", daemon=True)
        self._monitor.start()

    def _watch(self) -> None:
        restart_at: dict[int, float] = {}
        while not self._stopping.wait(0.5):
            with self._lock:
                if self._stopping.is_set():
                    return
                for i, proc in enumerate(self.procs):
                    if proc is None or proc.poll() is None:
                        continue
                    if i not in restart_at:
                        if time.monotonic() - self._started[i] >= self.STABLE_SECONDS:
                            self._failures[i] = 0
                        delay = self.RESTART_DELAY[
                            min(self._failures[i], len(self.RESTART_DELAY) - 1)
                        ]
                        self._failures[i] += 1
                        restart_at[i] = time.monotonic() + delay
                        log.warning(
                            "worker %d (pid %d) exited with %s; restarting in %.0f s",
                            i,
                            proc.pid,
                            proc.returncode,
                            delay,
                        )
                    elif time.monotonic() >= restart_at[i]:
                        del restart_at[i]
                        self._spawn(i)

    def stop(self, grace_seconds: float) -> None:
        """SIGTERM every worker (each finishes or hands back its job), SIGKILL after the grace."""
        self._stopping.set()
        with self._lock:
            procs = [p for p in self.procs if p is not None and p.poll() is None]
            for proc in procs:
                proc.send_signal(signal.SIGTERM)
        # A worker finishes its job within the grace, else hands it back at the next
        # tile: give it a little longer than the grace for that.
        deadline = time.monotonic() + grace_seconds + self.RELEASE_SECONDS
        for proc in procs:
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                # Its lease runs out and another worker takes the job up: nothing is lost.
                log.warning("worker pid %d did not stop in time: killing it", proc.pid)
                proc.kill()
                proc.wait()
        if self._monitor is not None:
            self._monitor.join(timeout=5)
