"""The client commands, on :class:`brass.Client`: ``submit``, ``get``, ``cancel``,
``retry``, ``priority``, ``jobs`` and ``workers``.

Errors become exit statuses: a refused scene or request 2 (the server's field errors
printed), anything else 1 (unreachable server, unknown job, failed job, a server
without the route).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from service.cli import farm_cli
from service.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    add_override_options,
    fail,
    load_settings,
    output_format,
    positive_float,
    scene_overrides,
)
from service.cli.progress import Progress
from service.cli.server import add_token_options

__all__ = ["register"]

HINT_AFTER_SECONDS = 2.0
"""A job still queued this long after submission makes the client look for live workers."""


def _client(args: argparse.Namespace):
    from brass.client import Client

    settings = load_settings(server=args.server, token=args.token, token_file=args.token_file)
    return Client(settings.server, settings.token_value or "")


def _run(action, args: argparse.Namespace) -> int:
    """``action(client, args)`` with the client's errors as exit statuses."""
    from brass.errors import BrassError, SceneRejected

    try:
        with _client(args) as client:
            return action(client, args)
    except SceneRejected as exc:
        return fail(EXIT_USAGE, str(exc))
    except BrassError as exc:
        return fail(EXIT_FAILED, str(exc))


class _Watcher:
    """``Job.wait``'s progress callback: the bar, and a hint (once) when the job is
    still queued after HINT_AFTER_SECONDS and the server lists no live worker."""

    def __init__(self, client, bar: Progress):
        self.client, self.bar = client, bar
        self.t0 = time.monotonic()
        self.hinted = False

    def __call__(self, job) -> None:
        self.bar.label = job.id[:12] if self.bar.tty else job.id
        self.bar.update(job.progress, job.status)
        waited = time.monotonic() - self.t0
        if not self.hinted and job.status == "queued" and waited >= HINT_AFTER_SECONDS:
            self.hinted = True
            if job.waiting:  # the server says why no live worker can run it
                self.bar.note(f"brass: job {job.id} waits: {job.waiting}")
            elif not self._active_workers():
                self.bar.note(
                    "brass: no live worker on this server: the job waits until one starts "
                    "(brass worker, or brass serve --workers N)"
                )

    def _active_workers(self) -> bool:
        """True also when the server cannot tell: a failed look must not stop the wait."""
        from brass.errors import BrassError

        try:
            return bool(self.client.workers(state="active"))
        except (BrassError, ValueError):
            return True


def _wait_and_save(client, job, args: argparse.Namespace) -> int:
    """Wait for ``job`` with a progress bar; save its image where ``-o`` says."""
    from brass.errors import WaitTimeout

    try:
        with Progress(job.id, enabled=not args.quiet) as bar:
            job.wait(timeout=args.timeout, progress=_Watcher(client, bar))
    except WaitTimeout as exc:
        waits = f": {exc.job.waiting}" if exc.job.status == "queued" and exc.job.waiting else ""
        return fail(
            EXIT_FAILED,
            f"job {job.id} is still {exc.job.status} after {args.timeout:g} s (--timeout)"
            f"{waits}; it goes on on the server (brass get {job.id})",
        )
    except KeyboardInterrupt:
        return fail(130, f"stopped waiting; job {job.id} goes on (brass get {job.id})")
    if job.status != "succeeded":
        reason = f": {job.error}" if job.error else ""
        return fail(EXIT_FAILED, f"job {job.id} {job.status}{reason}")
    _save(job, args.output)
    return EXIT_OK


def _save_preview(job, output: str | None) -> int:
    """Write the job's live preview (a PNG) to ``output`` or <job id>-preview.png."""
    try:
        print(job.save_preview(output))
    except ValueError as exc:  # an id that is no file name: -o names one
        return fail(EXIT_USAGE, f"{exc} (-o)")
    return EXIT_OK


def _save(job, output: str | None) -> None:
    out = job.save(output, output_format(output) if output else None)
    stats = job.stats
    print(
        f"{out}: job {job.id}, render {(stats.get('render_seconds') or 0) * 1e3:.1f} ms, "
        f"{stats.get('mrays_per_s') or 0:.1f} Mrays/s on {stats.get('device', '?')}"
    )
    from kernels.error_estimate import describe  # numpy only: light enough for the client

    if (line := describe(stats)) is not None:
        print(line)


def cmd_submit(args: argparse.Namespace) -> int:
    """Submit a scene to a Brass server; with --wait or -o, wait and save the image
    (to -o, else to <job id>.<ext> in the scene's output format)."""
    if args.output:
        output_format(args.output)  # a bad extension is refused before anything is sent
    overrides = scene_overrides(args)

    def action(client, args):
        try:
            scene = _read_scene(args.scene)
        except OSError as exc:
            return fail(EXIT_USAGE, f"cannot read {args.scene}: {exc.strerror}")
        try:
            job = client.submit(scene, priority=args.priority,
                                idempotency_key=args.idempotency_key, overrides=overrides,
                                base_dir=Path(args.scene).parent,
                                **farm_cli.submit_options(args))  # fmt: skip
        except OSError as exc:  # a mesh file the scene names
            return fail(EXIT_USAGE, f"{args.scene}: {exc}")
        except ValueError as exc:  # an override that does not fit the document
            return fail(EXIT_USAGE, f"{args.scene}: {exc}")
        if not (args.wait or args.output):
            print(job.id)
            return EXIT_OK
        return _wait_and_save(client, job, args)

    return _run(action, args)


def _read_scene(path: str) -> bytes:
    from brass.scene import MAX_SCENE_BYTES

    with open(path, "rb") as f:
        data = f.read(MAX_SCENE_BYTES + 1)
    if len(data) > MAX_SCENE_BYTES:
        raise OSError(0, f"over {MAX_SCENE_BYTES} bytes")
    return data


def cmd_get(args: argparse.Namespace) -> int:
    """Show a job; with --wait or -o, wait for it to finish and save its image
    (to -o, else to <job id>.<ext> in the scene's output format); with --preview,
    save the live preview now."""
    if args.output:
        fmt = output_format(args.output)
        if args.preview and fmt != "png":
            return fail(EXIT_USAGE, f"--preview: the preview is a PNG; -o {args.output} is {fmt}")

    def action(client, args):
        job = client.job(args.job)
        if args.preview:
            return _save_preview(job, args.output)
        if args.wait or args.output:
            return _wait_and_save(client, job, args)
        _print_job(job, args.json)
        return EXIT_OK

    return _run(action, args)


def cmd_cancel(args: argparse.Namespace) -> int:
    """Cancel a job: a queued one never starts, a running one stops within one tile."""
    return _run(lambda client, args: _print_job(client.job(args.job).cancel(), args.json), args)


def cmd_retry(args: argparse.Namespace) -> int:
    """Queue a failed or cancelled job again (servers with POST /v1/jobs/{id}/retry)."""

    def action(client, args):
        job = client.job(args.job).retry(failed_frames=args.failed_frames)
        if args.wait or args.output:
            return _wait_and_save(client, job, args)
        return _print_job(job, args.json)

    return _run(action, args)


def cmd_priority(args: argparse.Namespace) -> int:
    """Change a queued or running job's priority (higher runs first)."""
    return _run(
        lambda client, args: _print_job(
            client.job(args.job).set_priority(args.priority), args.json
        ),
        args,
    )


def _print_job(job, as_json: bool) -> int:
    if as_json:
        print(job.info.model_dump_json(indent=2, exclude_unset=True))
        return EXIT_OK
    stats = job.stats
    print(f"{job.id}  {job.status}  {job.progress * 100:.0f}%  attempts {job.info.attempts}")
    print(f"  created {job.info.created_at}  started {job.info.started_at or '-'}  "
          f"finished {job.info.finished_at or '-'}")  # fmt: skip
    if job.error:
        print(f"  error: {job.error}")
    if job.waiting:
        print(f"  waiting: {job.waiting}")
    if stats:
        print(f"  render {(stats.get('render_seconds') or 0):.3f} s, "
              f"{stats.get('mrays_per_s') or 0:.1f} Mrays/s on {stats.get('device', '?')}")  # fmt: skip
    return EXIT_OK


def cmd_jobs(args: argparse.Namespace) -> int:
    """List a Brass server's jobs, newest first."""

    def action(client, args):
        page = client.jobs(status=args.status, limit=args.limit, cursor=args.cursor,
                           **farm_cli.list_options(args))  # fmt: skip
        if args.json:
            body = {"jobs": [j.info.model_dump(exclude_unset=True) for j in page.jobs],
                    "next": page.next}  # fmt: skip
            print(json.dumps(body, indent=2))
            return EXIT_OK
        rows = [("ID", "STATUS", "PROGRESS", "PRIORITY", "CREATED", "RENDER")]
        for job in page.jobs:
            seconds = job.stats.get("render_seconds")
            rows.append((job.id, job.status, f"{job.progress * 100:.0f}%", str(job.info.priority),
                         job.info.created_at, f"{seconds:.3f} s" if seconds is not None else "-"))  # fmt: skip
        _table(rows)
        if page.next:
            print(f"(more: --cursor {page.next})", file=sys.stderr)
        return EXIT_OK

    return _run(action, args)


def cmd_workers(args: argparse.Namespace) -> int:
    """List the render workers on the server's job store, most recently started first."""

    def action(client, args):
        workers = client.workers(state=args.state)
        if args.json:
            print(json.dumps([w.model_dump() for w in workers], indent=2))
            return EXIT_OK
        rows = [("ID", "STATE", "DEVICE", "JOB", "DONE", "LAST HEARTBEAT")]
        for w in workers:
            rows.append((w.id, w.state, w.device or "-", w.current_job or "-", str(w.jobs_done),
                         w.last_heartbeat))  # fmt: skip
        _table(rows)
        return EXIT_OK

    return _run(action, args)


def _table(rows: list[tuple[str, ...]]) -> None:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())


def _add_client_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--server", help="API base URL (BRASS_SERVER; default http://127.0.0.1:8000)")
    add_token_options(p, "API token")


def _add_wait_options(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--wait",
        action="store_true",
        help=f"wait for {what}, showing its progress (follows its event stream, else polls)",
    )
    p.add_argument(
        "-o", "--output", help="save the image here (format from the extension; implies --wait)"
    )
    p.add_argument(
        "--timeout",
        type=positive_float,
        metavar="SECONDS",
        help="with --wait or -o: give up waiting after this long (exit 1; the job goes on)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def register(subparsers) -> None:
    """Add submit, get, cancel, retry, jobs and workers to ``brass``'s subcommands."""
    p = subparsers.add_parser(
        "submit", help="submit a scene to a server", description=cmd_submit.__doc__
    )
    p.add_argument("scene", help="scene document (JSON)")
    _add_client_options(p)
    _add_wait_options(p, "the job")
    p.add_argument("--priority", type=int, default=0, help="higher runs first (default 0)")
    p.add_argument("--idempotency-key", help="resubmitting with the same key returns the same job")
    farm_cli.add_submit_options(p)
    add_override_options(p)
    p.set_defaults(func=cmd_submit)

    for name, func, help_ in (
        ("get", cmd_get, "show a job, or save its image"),
        ("cancel", cmd_cancel, "cancel a job"),
        ("retry", cmd_retry, "queue a failed or cancelled job again"),
    ):
        p = subparsers.add_parser(name, help=help_, description=func.__doc__)
        p.add_argument("job", help="the job id")
        _add_client_options(p)
        p.add_argument("--json", action="store_true", help="the job as JSON")
        if func is not cmd_cancel:
            _add_wait_options(p, "the job to finish")
        if func is cmd_retry:
            p.add_argument("--failed-frames", action="store_true", help="only its failed frames")
        if func is cmd_get:
            p.add_argument(
                "--preview", action="store_true",
                help="save the live preview (PNG) of the frame rendering now to -o "
                "(default <job id>-preview.png), without waiting",
            )  # fmt: skip
        p.set_defaults(func=func)

    p = subparsers.add_parser(
        "priority", help="change a job's priority", description=cmd_priority.__doc__
    )
    p.add_argument("job", help="the job id")
    p.add_argument("priority", type=int, help="the new priority (higher runs first)")
    _add_client_options(p)
    p.add_argument("--json", action="store_true", help="the job as JSON")
    p.set_defaults(func=cmd_priority)

    p = subparsers.add_parser("jobs", help="list a server's jobs", description=cmd_jobs.__doc__)
    _add_client_options(p)
    p.add_argument("--status", choices=["queued", "running", "succeeded", "failed", "cancelled"])
    p.add_argument("--limit", type=int, default=50, help="at most this many (≤ 500)")
    p.add_argument("--cursor", help="the next page (printed after a full page)")
    farm_cli.add_list_options(p)
    p.add_argument("--json", action="store_true", help="the raw JSON page")
    p.set_defaults(func=cmd_jobs)

    p = subparsers.add_parser(
        "workers", help="list a server's render workers", description=cmd_workers.__doc__
    )
    _add_client_options(p)
    p.add_argument("--state", choices=["active", "lost", "stopped"])
    p.add_argument("--json", action="store_true", help="the raw JSON list")
    p.set_defaults(func=cmd_workers)
