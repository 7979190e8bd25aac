"""The client commands: ``brass submit`` and ``brass jobs``, over the HTTP API."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from service.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    fail,
    load_settings,
    output_format,
    positive_float,
    read_scene_file,
)
from service.cli.server import add_token_options

__all__ = ["ProgressBar", "register", "wait_for"]


class ClientError(Exception):
    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


def _client(args: argparse.Namespace):
    import httpx

    settings = load_settings(server=args.server, token=args.token, token_file=args.token_file)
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


class WaitTimeout(Exception):
    """``--timeout`` ran out; the job goes on on the server."""

    def __init__(self, job: dict, seconds: float):
        super().__init__(
            f"job {job['id']} is still {job['status']} after {seconds:g} s (--timeout); "
            "it goes on on the server (brass jobs shows it)"
        )


HINT_AFTER_SECONDS = 2.0
"""A job still queued this long after submission makes the client look for live workers."""


def no_worker_hint(client) -> str | None:
    """A hint when the server's ``/v1/workers`` lists no active worker, else None
    (also when the server cannot tell: an error here must not stop the wait)."""
    try:
        workers = _request(client, "GET", "/v1/workers", params={"state": "active"}).json()
    except (ClientError, ValueError):
        return None
    if workers.get("workers"):
        return None
    return (
        "no live worker on this server: the job waits until one starts "
        "(brass worker, or brass serve --workers N)"
    )


def wait_for(
    client,
    job: dict,
    *,
    interval: float = 0.2,
    bar: ProgressBar | None = None,
    timeout: float | None = None,
) -> dict:
    """Poll the job until it has finished; show progress on ``bar``.

    Raises :class:`WaitTimeout` after ``timeout`` seconds (None: no limit). Prints a
    hint on stderr, once, when the job is still queued and no worker is alive."""
    url = job["links"]["self"]
    t0 = time.monotonic()
    hinted = False
    try:
        while True:
            if bar:
                bar.update(job)
            if job["status"] in FINISHED:
                return job
            waited = time.monotonic() - t0
            if timeout is not None and waited >= timeout:
                raise WaitTimeout(job, timeout)
            if not hinted and job["status"] == "queued" and waited >= HINT_AFTER_SECONDS:
                hinted = True
                hint = no_worker_hint(client)
                if hint:
                    if bar:
                        bar.close()
                    print(f"brass: {hint}", file=sys.stderr)
            pause = interval if timeout is None else min(interval, max(0.0, timeout - waited))
            time.sleep(pause)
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
            bar = None if args.quiet else ProgressBar()
            job = wait_for(client, job, bar=bar, timeout=args.timeout)
            if job["status"] != "succeeded":
                reason = f": {job['error']}" if job.get("error") else ""
                return fail(EXIT_FAILED, f"job {job['id']} {job['status']}{reason}")
            image = _request(
                client, "GET", job["links"]["image"], params={"format": fmt} if fmt else None
            )
        except ClientError as exc:
            return fail(exc.code, str(exc))
        except WaitTimeout as exc:
            return fail(EXIT_FAILED, str(exc))
        except KeyboardInterrupt:
            if job is None:
                return fail(130, "interrupted")
            return fail(130, f"stopped waiting; job {job['id']} goes on (brass jobs shows it)")
    _save_image(args, job, image)
    return EXIT_OK


def _save_image(args: argparse.Namespace, job: dict, image) -> None:
    out = Path(args.output or f"{job['id']}{_extension(image.headers.get('content-type'))}")
    out.write_bytes(image.content)
    stats = job.get("stats") or {}
    print(
        f"{out}: job {job['id']}, render {stats.get('render_seconds', 0) * 1e3:.1f} ms, "
        f"{stats.get('mrays_per_s', 0):.1f} Mrays/s on {stats.get('device', '?')}"
    )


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
            return fail(exc.code, str(exc))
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


def _add_client_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--server", help="API base URL (BRASS_SERVER; default http://127.0.0.1:8000)")
    add_token_options(p, "API token")


def register(subparsers) -> None:
    """Add submit and jobs to ``brass``'s subcommands."""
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
    p.add_argument(
        "--timeout",
        type=positive_float,
        metavar="SECONDS",
        help="with --wait or -o: give up waiting after this long (exit 1; the job goes on)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_submit)

    p = subparsers.add_parser("jobs", help="list a server's jobs", description=cmd_jobs.__doc__)
    _add_client_options(p)
    p.add_argument("--status", choices=["queued", "running", "succeeded", "failed", "cancelled"])
    p.add_argument("--limit", type=int, default=50, help="at most this many (≤ 500)")
    p.add_argument("--cursor", help="the next page (printed after a full page)")
    p.add_argument("--json", action="store_true", help="the raw JSON page")
    p.set_defaults(func=cmd_jobs)
