"""The service's commands: ``brass serve``, ``brass worker``, ``brass submit``, ``brass jobs``.

:func:`register` adds them to ``brass``'s argparse subcommands (``service/cli.py``).
Imports of the server, the store and the renderer happen inside the commands, so that
``brass render`` does not pay for them.

Exit codes, as for the rest of ``brass``: 0 success; 1 a failed job, an unreachable
server or a server error; 2 bad arguments, settings or a refused scene.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from service.cli import EXIT_FAILED, EXIT_OK, EXIT_USAGE, _fail, output_format, read_scene_file

log = logging.getLogger("brass.serve")

__all__ = ["WorkerPool", "register"]


def _settings(**overrides):
    """Settings from the environment, with the flags that were given on top."""
    from pydantic import ValidationError

    from service.settings import Settings

    given = {k: v for k, v in overrides.items() if v is not None}
    try:
        return Settings(**given)
    except ValidationError as exc:
        lines = "\n".join(
            f"  {'.'.join(str(p) for p in e['loc']) or 'settings'}: {e['msg']}"
            for e in exc.errors()
        )
        raise SystemExit(
            _fail(EXIT_USAGE, f"bad settings (flags or BRASS_* variables):\n{lines}")
        ) from None


# ---------------------------------------------------------------------------
# brass serve


class WorkerPool:
    """N ``brass worker`` processes beside the API; restarts one that dies.

    A worker reads the same BRASS_* environment as we do; the data directory and
    the database, which may have come from our flags, are passed as flags. Each
    worker is told our pid and stops (handing its job back) if we disappear,
    so a ``brass serve`` killed with SIGKILL leaves no orphan rendering on.
    """

    RESTART_DELAY = (1.0, 2.0, 5.0, 10.0, 30.0)
    RELEASE_SECONDS = 15.0

    def __init__(self, settings, count: int):
        self.settings = settings
        self.count = count
        self.procs: list[subprocess.Popen | None] = [None] * count
        self._failures = [0] * count
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._monitor: threading.Thread | None = None

    def _command(self) -> list[str]:
        return [
            sys.executable,
            "-m",
            "service",
            "worker",
            "--data-dir",
            str(self.settings.data_dir),
            "--database",
            self.settings.database,
            "--parent-pid",
            str(os.getpid()),
        ]

    def _spawn(self, i: int) -> None:
        # A session of its own: a Ctrl-C at the terminal reaches serve, which stops
        # the workers in order, not every worker at once.
        proc = subprocess.Popen(self._command(), start_new_session=True)
        self.procs[i] = proc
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


def cmd_serve(args: argparse.Namespace) -> int:
    """Run the HTTP API and local render workers until SIGTERM or Ctrl-C."""
    import uvicorn

    settings = _settings(
        host=args.host,
        port=args.port,
        data_dir=args.data_dir,
        database_url=args.database,
        workers=args.workers,
        token=args.token,
        insecure_bind=True if args.insecure_bind else None,
    )
    try:
        settings.check_bind()
    except ValueError as exc:
        return _fail(EXIT_USAGE, str(exc))
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )

    # Stop signals only set a flag here: uvicorn captures them while it runs and
    # re-raises them once it has stopped; we then stop the workers ourselves.
    stop = threading.Event()

    def _on_signal(signum, _frame):
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, _on_signal)

    from service.main import create_app
    from service.server import uvicorn_config

    app = create_app(settings)  # opens (and migrates) the store before any worker starts
    pool = WorkerPool(settings, settings.workers)
    server = uvicorn.Server(
        uvicorn_config(
            app,
            settings,
            log_level=args.log_level,
            timeout_graceful_shutdown=10,
            access_log=args.access_log,
        )
    )
    pool.start()
    try:
        if not stop.is_set():
            server.run()
    finally:
        log.info("stopping %d worker(s)", settings.workers)
        pool.stop(settings.shutdown_grace_seconds)
        app.state.store.close()
    return EXIT_OK if server.started or stop.is_set() else EXIT_FAILED


# ---------------------------------------------------------------------------
# brass worker


def _exit_with_parent(parent_pid: int) -> None:
    """Stop (SIGTERM to ourselves: finish or hand back the job) once ``parent_pid`` is gone."""

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="brass-parent-watch", daemon=True).start()


def cmd_worker(args: argparse.Namespace) -> int:
    """Run one render worker: take jobs from the store and render them."""
    settings = _settings(data_dir=args.data_dir, database_url=args.database, device=args.device)
    logging.basicConfig(
        level=args.log_level.upper(),
        format=f"%(asctime)s worker[{os.getpid()}] %(name)s %(levelname)s %(message)s",
    )
    if args.parent_pid:
        _exit_with_parent(args.parent_pid)
    from jobs.worker import run_worker_process

    run_worker_process(
        settings.database,
        settings.data_dir,
        device=settings.device,
        lease_seconds=settings.lease_seconds,
        poll_seconds=settings.poll_seconds,
        idle_poll_seconds=settings.idle_poll_seconds,
        limits=settings.scene_limits,
        tile_rows=settings.tile_rows,
        shutdown_grace=settings.shutdown_grace_seconds,
    )
    return EXIT_OK


# ---------------------------------------------------------------------------
# The client: brass submit, brass jobs


class ClientError(Exception):
    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


def _client(args: argparse.Namespace):
    import httpx

    settings = _settings(server=args.server, token=args.token)
    headers = {"User-Agent": "brass-cli"}
    if settings.token_value:
        headers["Authorization"] = f"Bearer {settings.token_value}"
    return httpx.Client(base_url=settings.server.rstrip("/"), headers=headers, timeout=60.0)


def _problem_text(response) -> str:
    """A server's problem document (or whatever it sent) as lines for a person."""
    try:
        body = response.json()
    except ValueError:
        return f"HTTP {response.status_code}: {response.text[:500]}"
    if not isinstance(body, dict):
        return f"HTTP {response.status_code}: {body}"
    text = f"HTTP {response.status_code} {body.get('title', '')}: {body.get('detail', '')}"
    for err in body.get("errors") or []:
        text += f"\n  {err.get('path') or '(document)'}: {err.get('message')}"
    return text


def _request(client, method: str, url: str, **kw):
    import httpx

    try:
        response = client.request(method, url, **kw)
    except httpx.HTTPError as exc:
        raise ClientError(
            EXIT_FAILED, f"cannot reach the server at {client.base_url}: {exc}"
        ) from None
    if response.status_code >= 400:
        code = EXIT_USAGE if response.status_code in (400, 413, 415, 422) else EXIT_FAILED
        raise ClientError(code, _problem_text(response))
    return response


class ProgressBar:
    """A one-line progress bar on a terminal; plain lines (on each change of state) elsewhere."""

    WIDTH = 30

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.tty = stream.isatty()
        self.last_state = None
        self.t0 = time.monotonic()

    def update(self, job: dict) -> None:
        status, progress = job["status"], float(job.get("progress") or 0.0)
        if self.tty:
            filled = int(round(progress * self.WIDTH))
            bar = "#" * filled + "-" * (self.WIDTH - filled)
            elapsed = time.monotonic() - self.t0
            self.stream.write(
                f"\r{job['id'][:12]} [{bar}] {progress * 100:5.1f}% {status:<9} {elapsed:6.1f} s"
            )
            self.stream.flush()
        elif status != self.last_state:
            print(f"{job['id']}: {status}", file=self.stream)
        self.last_state = status

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


FINISHED = ("succeeded", "failed", "cancelled")


def wait_for(client, job: dict, *, interval: float = 0.2, bar: ProgressBar | None = None) -> dict:
    """Poll the job until it has finished; show progress on ``bar``."""
    url = job["links"]["self"]
    try:
        while True:
            if bar:
                bar.update(job)
            if job["status"] in FINISHED:
                return job
            time.sleep(interval)
            interval = min(interval * 1.25, 2.0)
            job = _request(client, "GET", url).json()
    finally:
        if bar:
            bar.close()


def cmd_submit(args: argparse.Namespace) -> int:
    """Submit a scene to a Brass server; with --wait or -o, wait and save the image."""
    fmt = output_format(args.output) if args.output else None
    body = read_scene_file(args.scene)
    headers = {"Content-Type": "application/json"}
    if args.idempotency_key:
        headers["Idempotency-Key"] = args.idempotency_key
    params = {"priority": args.priority} if args.priority else None
    job = None
    with _client(args) as client:
        try:
            job = _request(
                client, "POST", "/v1/jobs", content=body, headers=headers, params=params
            ).json()
            if not (args.wait or args.output):
                print(job["id"])
                return EXIT_OK
            job = wait_for(client, job, bar=None if args.quiet else ProgressBar())
            if job["status"] != "succeeded":
                reason = f": {job['error']}" if job.get("error") else ""
                return _fail(EXIT_FAILED, f"job {job['id']} {job['status']}{reason}")
            image = _request(
                client, "GET", job["links"]["image"], params={"format": fmt} if fmt else None
            )
        except ClientError as exc:
            return _fail(exc.code, str(exc))
        except KeyboardInterrupt:
            if job is None:
                return _fail(130, "interrupted")
            return _fail(130, f"stopped waiting; job {job['id']} goes on (brass jobs shows it)")
    out = Path(args.output or f"{job['id']}{_extension(image.headers.get('content-type'))}")
    out.write_bytes(image.content)
    stats = job.get("stats") or {}
    print(
        f"{out}: job {job['id']}, render {stats.get('render_seconds', 0) * 1e3:.1f} ms, "
        f"{stats.get('mrays_per_s', 0):.1f} Mrays/s on {stats.get('device', '?')}"
    )
    return EXIT_OK


def _extension(content_type: str | None) -> str:
    from kernels.image import FORMATS

    media = (content_type or "").split(";")[0].strip()
    return next((f.extension for f in FORMATS.values() if f.content_type == media), ".img")


def cmd_jobs(args: argparse.Namespace) -> int:
    """List a Brass server's jobs, newest first."""
    params = {"limit": args.limit}
    if args.status:
        params["status"] = args.status
    if args.cursor:
        params["cursor"] = args.cursor
    with _client(args) as client:
        try:
            page = _request(client, "GET", "/v1/jobs", params=params).json()
        except ClientError as exc:
            return _fail(exc.code, str(exc))
    if args.json:
        print(json.dumps(page, indent=2))
        return EXIT_OK
    rows = [("ID", "STATUS", "PROGRESS", "PRIORITY", "CREATED", "RENDER")]
    for job in page["jobs"]:
        seconds = (job.get("stats") or {}).get("render_seconds")
        rows.append(
            (
                job["id"],
                job["status"],
                f"{job['progress'] * 100:.0f}%",
                str(job["priority"]),
                job["created_at"],
                f"{seconds:.3f} s" if seconds is not None else "-",
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
    if page.get("next"):
        print(f"(more: --cursor {page['next']})", file=sys.stderr)
    return EXIT_OK


# ---------------------------------------------------------------------------


def _add_client_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--server", help="API base URL (BRASS_SERVER; default http://127.0.0.1:8000)")
    p.add_argument("--token", help="API token (BRASS_TOKEN)")


def _add_store_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--data-dir", type=Path, help="data directory (BRASS_DATA_DIR; default ./brass-data)"
    )
    p.add_argument(
        "--database", help="job store URL (BRASS_DATABASE_URL; default sqlite:///DATA_DIR/brass.db)"
    )
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])


def register(subparsers) -> None:
    """Add serve, worker, submit and jobs to ``brass``'s subcommands."""
    p = subparsers.add_parser(
        "serve", help="run the HTTP API and render workers", description=cmd_serve.__doc__
    )
    p.add_argument("--host", help="address to bind (BRASS_HOST; default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (BRASS_PORT; default 8000)")
    _add_store_options(p)
    p.add_argument(
        "--workers",
        type=int,
        help="render worker processes (BRASS_WORKERS; default 1; 0: API only)",
    )
    p.add_argument("--token", help="API token every /v1 call must carry (BRASS_TOKEN)")
    p.add_argument(
        "--insecure-bind",
        action="store_true",
        help="allow a non-loopback --host without a token (BRASS_INSECURE_BIND)",
    )
    p.add_argument("--access-log", action="store_true", help="log every request")
    p.set_defaults(func=cmd_serve)

    p = subparsers.add_parser(
        "worker", help="run one render worker", description=cmd_worker.__doc__
    )
    _add_store_options(p)
    p.add_argument("--device", default=None, help="OpenCL device name substring (BRASS_DEVICE)")
    p.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_worker)

    p = subparsers.add_parser(
        "submit", help="submit a scene to a server", description=cmd_submit.__doc__
    )
    p.add_argument("scene", help="scene document (JSON)")
    _add_client_options(p)
    p.add_argument("--wait", action="store_true", help="wait for the job, showing its progress")
    p.add_argument(
        "-o", "--output", help="save the image here (implies --wait; format from the extension)"
    )
    p.add_argument("--priority", type=int, default=0, help="higher runs first (default 0)")
    p.add_argument("--idempotency-key", help="resubmitting with the same key returns the same job")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_submit)

    p = subparsers.add_parser("jobs", help="list a server's jobs", description=cmd_jobs.__doc__)
    _add_client_options(p)
    p.add_argument("--status", choices=["queued", "running", "succeeded", "failed", "cancelled"])
    p.add_argument("--limit", type=int, default=50, help="at most this many (≤ 500)")
    p.add_argument("--cursor", help="the next page (printed after a full page)")
    p.add_argument("--json", action="store_true", help="the raw JSON page")
    p.set_defaults(func=cmd_jobs)
