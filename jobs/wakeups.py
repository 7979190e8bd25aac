"""Wake-ups: an idle worker waits for "a job may be claimable now" instead of
polling.

* PostgreSQL: a transaction that makes a job claimable (submit, release, a reaped
  lease) sends ``NOTIFY brass_jobs``; idle workers ``LISTEN`` on a connection of
  their own (:class:`PgListener`).
* A SQLite file (one host): each idle worker binds a Unix datagram socket in a
  directory named after the database file, and such a transaction sends one byte to
  each after it commits (:class:`SocketListener`). The directory is made by this
  user with mode 0700; one that someone else made, or that others can write, is
  refused (:func:`private_dir`), so no other local user can listen in or plant
  sockets.
* An in-memory SQLite: nothing wakes a worker; :meth:`Wakeups.wait_for_work` sleeps
  and the worker polls.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import stat
import time
import uuid
from pathlib import Path

__all__ = ["CHANNEL", "PgListener", "SocketListener", "Wakeups", "private_dir"]

log = logging.getLogger("brass.store")

CHANNEL = "brass_jobs"
"""The LISTEN/NOTIFY channel: a job may be claimable now."""


def application_name() -> str:
    return f"brass:{socket.gethostname()}:{os.getpid()}"[:63]


def private_dir(path: Path) -> Path:
    """``path``, a directory only this user can use: created 0700 if missing, else
    checked (a real directory, owned by us, no access for group or others).
    PermissionError naming the path and the fix otherwise."""
    with contextlib.suppress(FileExistsError):
        os.mkdir(path, 0o700)
    st = os.lstat(path)
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise PermissionError(
            f"wake-up directory {path} is not a private directory of this user "
            f"(uid {st.st_uid}, mode {stat.filemode(st.st_mode)}; expected uid {os.getuid()}, "
            f"drwx------): remove it, or run every process of this job store as its owner"
        )
    return path


class PgListener:
    """``LISTEN brass_jobs`` on a dedicated autocommit psycopg connection.

    :meth:`wait` returns True when a notification arrived (or the connection was just
    (re)opened, when one may have been missed), False after ``timeout`` seconds of
    silence. A lost connection is reopened on a later call, at most once a second;
    meanwhile :meth:`wait` just sleeps, so a worker falls back to polling.
    """

    RECONNECT_SECONDS = 1.0

    def __init__(self, conninfo: str, channel: str = CHANNEL):
        self.conninfo = conninfo
        self.channel = channel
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
                application_name=application_name() + ":listen",
            )
            conn.execute(f"LISTEN {self.channel}")
        except psycopg.Error as exc:
            self._retry_at = time.monotonic() + self.RECONNECT_SECONDS
            log.warning("LISTEN %s: cannot connect (%s); polling meanwhile", self.channel, exc)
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
            log.warning("LISTEN %s: connection lost (%s)", self.channel, exc)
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
        private_dir(directory)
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


class Wakeups:
    """What :meth:`jobs.store.JobStore.wait_for_work` waits on (one listener per
    store, opened on first use)."""

    def __init__(self, backend):
        self.backend = backend
        self._listener = None

    def wait_for_work(self, timeout: float) -> bool:
        """Block up to ``timeout`` seconds for a job to become claimable: True as soon
        as a submit, release or reap is notified. Where nothing notifies (an in-memory
        SQLite), sleep and return False: the caller polls."""
        if self._listener is None:
            self._listener = self.backend.listener()
            if self._listener is None:
                time.sleep(timeout)
                return False
        return self._listener.wait(timeout)

    @property
    def notifies(self) -> bool:
        """Does :meth:`wait_for_work` wake on new work (else an idle worker must poll)?"""
        return self.backend.notifies

    def close(self) -> None:
        if self._listener is not None:
            self._listener.close()
            self._listener = None
