"""``brass serve`` (the API and its local workers) and ``brass worker`` (one worker).

Imports of the server, the store and the renderer happen inside the commands, so that
``brass render`` does not pay for them. Secrets are best given as ``BRASS_TOKEN`` /
``BRASS_TOKEN_FILE`` and ``BRASS_DATABASE_URL``: a flag's value is on the command line,
which ``ps`` shows to every user.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
import time
from pathlib import Path

from service.cli.common import EXIT_FAILED, EXIT_OK, EXIT_USAGE, fail, load_settings
from service.supervisor import WorkerPool

__all__ = ["add_token_options", "register"]

log = logging.getLogger("brass.serve")


def add_token_options(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--token", help=f"{what} (BRASS_TOKEN; visible in ps: prefer the variable)")
    p.add_argument(
        "--token-file",
        type=Path,
        help="read the token from this file's first line (BRASS_TOKEN_FILE)",
    )


def cmd_serve(args: argparse.Namespace) -> int:
    """Run the HTTP API and local render workers until SIGTERM or Ctrl-C."""
    import uvicorn

    flags = ("host", "port", "data_dir", "workers", "token", "token_file", "worker_tags")
    settings = load_settings(
        database_url=args.database,
        insecure_bind=True if args.insecure_bind else None,
        **{name: getattr(args, name) for name in flags},
    )
    try:
        settings.check_bind()
    except ValueError as exc:
        return fail(EXIT_USAGE, str(exc))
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

    from service.http_server import uvicorn_config
    from service.main import create_app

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


def _exit_with_parent(parent_pid: int) -> None:
    """Stop (SIGTERM to ourselves: finish or hand back the job) once ``parent_pid`` is gone."""

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="brass-parent-watch", daemon=True).start()


def cmd_worker(args: argparse.Namespace) -> int:
    """Run one render worker: take jobs from the store and render them."""
    settings = load_settings(
        data_dir=args.data_dir, database_url=args.database, device=args.device,
        worker_tags=args.tags,
    )  # fmt: skip
    logging.basicConfig(
        level=args.log_level.upper(),
        format=f"%(asctime)s worker[{os.getpid()}] %(name)s %(levelname)s %(message)s",
    )
    if args.parent_pid:
        _exit_with_parent(args.parent_pid)
    from jobs.worker import run_worker_process

    # A worker of brass serve (--parent-pid) shares its API's data directory: only
    # there is a PostgreSQL image worth caching on this host as it is stored.
    run_worker_process(settings.database, settings.data_dir, **settings.worker_options(),
                       cache_puts=bool(args.parent_pid))  # fmt: skip
    return EXIT_OK


def _add_store_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--data-dir", type=Path, help="data directory (BRASS_DATA_DIR; default ./brass-data)"
    )
    p.add_argument(
        "--database", help="job store URL (BRASS_DATABASE_URL; default sqlite:///DATA_DIR/brass.db)"
    )
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])


def register(subparsers) -> None:
    """Add serve and worker to ``brass``'s subcommands."""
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
    add_token_options(p, "API token every /v1 call must carry")
    p.add_argument(
        "--insecure-bind",
        action="store_true",
        help="allow a non-loopback --host without a token (BRASS_INSECURE_BIND)",
    )
    p.add_argument("--access-log", action="store_true", help="log every request")
    p.add_argument(
        "--worker-tags",
        metavar="TAGS",
        help="tags of its workers, e.g. fp64,big (BRASS_WORKER_TAGS)",
    )
    p.set_defaults(func=cmd_serve)

    p = subparsers.add_parser(
        "worker", help="run one render worker", description=cmd_worker.__doc__
    )
    _add_store_options(p)
    p.add_argument("--device", default=None, help="OpenCL device name substring (BRASS_DEVICE)")
    p.add_argument(
        "--tags",
        metavar="TAGS",
        help="run only jobs requiring none but these tags, e.g. fp64,big (BRASS_WORKER_TAGS; "
        "fp64 is added when the device has it)",
    )
    p.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_worker)
