"""Start a real ``brass serve`` for a benchmark and wait until it answers ``/healthz``.

The benchmarks that measure the service run it as a subprocess
(``python -m service serve`` from the repository root) on 127.0.0.1 and a free port::

    with serving(data_dir, workers=1, env=clean_env(BRASS_MAX_QUEUE=100000)) as server:
        httpx.get(f"{server.url}/v1/jobs")

``start_serve`` returns the running :class:`Server` (stop it with
:meth:`Server.stop`); ``serving`` is the same as a context manager that stops it
on exit. Either raises ``SystemExit`` (naming the log file, or the exit code)
when the server exits before it answers or does not answer within ``timeout``.

Imports only the standard library and httpx.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on just now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def clean_env(**extra: object) -> dict[str, str]:
    """This process's environment without its ``BRASS_*`` variables (so that the
    server runs on its defaults), plus ``extra``, each value as a string."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("BRASS_")}
    env.update((k, str(v)) for k, v in extra.items())
    return env


@dataclass
class Server:
    """A running ``brass serve``: its process, port, base URL and log file (if any)."""

    proc: subprocess.Popen
    port: int
    url: str
    log: Path | None = None

    def stop(self, timeout: float = 30.0) -> None:
        """SIGTERM, wait up to ``timeout`` seconds for it to exit, then SIGKILL."""
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def start_serve(
    data_dir: Path | str,
    *,
    workers: int = 0,
    port: int | None = None,
    database: str | None = None,
    env: Mapping[str, str] | None = None,
    args: Sequence[str] = (),
    log: Path | None = None,
    keep_stderr: bool = False,
    cwd: Path | str | None = None,
    timeout: float = 60.0,
) -> Server:
    """Start ``python -m service serve`` and return it once ``GET /healthz`` answers 200.

    ``data_dir``, ``workers``, ``port`` (default: a free one) and ``database``
    (default: the server's SQLite in the data dir) become its options, ``args`` are
    added after them (e.g. ``("--log-level", "warning")``). ``env`` is the server's
    whole environment (default: this process's; see :func:`clean_env`). Its stdout
    and stderr are appended to ``log``, or else discarded; ``keep_stderr`` leaves
    stderr on this process's instead. ``cwd``: the checkout it runs from (default:
    this one). Raises ``SystemExit`` if it exits first or does not answer within
    ``timeout`` seconds (then it is killed).
    """
    port = free_port() if port is None else port
    cmd = [sys.executable, "-m", "service", "serve", "--port", str(port)]
    cmd += ["--workers", str(workers), "--data-dir", str(data_dir)]
    cmd += ["--database", database] if database else []
    cmd += list(args)
    stderr = None if keep_stderr else subprocess.STDOUT if log else subprocess.DEVNULL
    with open(log, "ab") if log else contextlib.nullcontext(subprocess.DEVNULL) as out:
        # the child keeps its own copy of the log's descriptor
        proc = subprocess.Popen(
            cmd, cwd=cwd or REPO, env=None if env is None else dict(env), stdout=out, stderr=stderr
        )
    server = Server(proc, port, f"http://127.0.0.1:{port}", log)
    see = f"; see {log}" if log else ""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"brass serve exited with {proc.returncode}{see}")
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"{server.url}/healthz", timeout=5).status_code == 200:
                return server
        time.sleep(0.1)
    server.stop(timeout=0)
    raise SystemExit(f"brass serve did not answer /healthz in {timeout:g} s{see}")


@contextlib.contextmanager
def serving(data_dir: Path | str, *, stop_timeout: float = 30.0, **kw) -> Iterator[Server]:
    """:func:`start_serve` (same arguments) as a context manager: the server is
    stopped on exit (:meth:`Server.stop`, waiting up to ``stop_timeout`` s)."""
    server = start_serve(data_dir, **kw)
    try:
        yield server
    finally:
        server.stop(stop_timeout)
