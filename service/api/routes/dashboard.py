"""The dashboard at ``/`` (static files inside the package, no CDN, no build step)
and ``GET /v1/stats/queue``, the queue panel's numbers from the job store.

The page and its files need no token: they hold no data. Everything the page
shows it fetches from ``/v1`` with the token the user typed (``Authorization``
header, never a URL). The page's policy allows scripts, styles, images and requests
from this server only, and ``blob:`` images (thumbnails fetched with the token).
"""

from __future__ import annotations

from datetime import timedelta
from importlib import resources

import sqlalchemy as sa
from fastapi import APIRouter
from fastapi.responses import Response
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from jobs.models import JobStatus, iso_utc
from jobs.schema import jobs as jobs_t
from jobs.store import JobStore
from service.api.deps import StoreDep
from service.problems import Problem
from service.schemas import problem_responses

__all__ = ["DASHBOARD_POLICY", "QueueStats", "pages", "queue_stats", "stats"]

# No inline script or style anywhere on the page: everything is in the files below.
DASHBOARD_POLICY = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob:; "
    "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
# The files served, by URL name: an allow-list, so no request names a file to open.
FILES = {
    **dict.fromkeys(
        ("app.js", "core.js", "jobs.js", "job.js", "workers.js"), "text/javascript; charset=utf-8"
    ),
    "app.css": "text/css; charset=utf-8",
    "icon.svg": "image/svg+xml",
}
STATIC = "/dashboard"
WINDOW_MINUTES = 60

pages = APIRouter(include_in_schema=False)
stats = APIRouter(prefix="/stats", tags=["stats"])


def _file(name: str) -> bytes:
    return resources.files("service.dashboard").joinpath(name).read_bytes()


def _page_response(body: bytes, media_type: str) -> Response:
    return Response(
        body,
        media_type=media_type,
        headers={
            "Content-Security-Policy": DASHBOARD_POLICY,
            "Cache-Control": "no-cache",
            "X-Content-Type-Options": "nosniff",
            "Referrer-Policy": "no-referrer",
        },
    )


@pages.get("/")
def dashboard() -> Response:
    return _page_response(_file("index.html"), "text/html; charset=utf-8")


@pages.get(STATIC + "/{name}")
def dashboard_file(name: str) -> Response:
    if name not in FILES:
        raise Problem(404, f"the dashboard has no file {name!r}", type="not-found")
    return _page_response(_file(name), FILES[name])


class QueueStats(BaseModel):
    """The queue now and over the last hour, from the job store (every API host and
    worker shares it, so every host answers the same)."""

    depth: int = Field(description="jobs queued now")
    running: int = Field(description="jobs running now")
    window_minutes: int = Field(description="how many minutes `finished` covers")
    finished: list[dict[str, int]] = Field(
        description="per minute, oldest first: {succeeded, failed, cancelled} jobs that "
        "finished in that minute; the last entry is the current minute"
    )
    as_of: str = Field(description="the store's clock when counted (UTC)")


def queue_stats(store: JobStore, minutes: int = WINDOW_MINUTES) -> QueueStats:
    """Count queued and running jobs, and the jobs finished in each of the last
    ``minutes`` minutes by outcome. Reads two columns of the jobs finished in the
    window, bucketed here: minute truncation differs between SQLite and PostgreSQL."""
    now = store.now()
    start = now.replace(second=0, microsecond=0) - timedelta(minutes=minutes - 1)
    outcomes = (JobStatus.SUCCEEDED.value, JobStatus.FAILED.value, JobStatus.CANCELLED.value)
    buckets = [dict.fromkeys(outcomes, 0) for _ in range(minutes)]
    # (status, finished_at) is ix_jobs_finished: the read is an index range per outcome
    stmt = sa.select(jobs_t.c.finished_at, jobs_t.c.status).where(
        jobs_t.c.status.in_(outcomes), jobs_t.c.finished_at >= start
    )
    for finished_at, status in store.db.all(stmt):
        index = int((finished_at - start).total_seconds() // 60)
        if 0 <= index < minutes and status in outcomes:
            buckets[index][status] += 1
    counts = store.counts()
    return QueueStats(
        depth=counts[JobStatus.QUEUED.value],
        running=counts[JobStatus.RUNNING.value],
        window_minutes=minutes,
        finished=buckets,
        as_of=iso_utc(now),
    )


@stats.get("/queue", response_model=QueueStats, responses=problem_responses(401, 422))
async def get_queue_stats(store: StoreDep) -> QueueStats:
    """Queue depth and running jobs now, and jobs finished per minute over the last
    hour (the dashboard's queue panel)."""
    return await run_in_threadpool(queue_stats, store)
