"""Prometheus metrics, read from the job store (the workers are other processes).

Render time and rays come from the ``stats`` of succeeded jobs. A succeeded job never
changes again, so :class:`RenderTotals` counts each one once and, on each scrape,
reads only the jobs created since the oldest job that was still unfinished at the
previous scrape (newest first, stopping there): a scrape costs about the queue's
length, not the whole history. A restarted API process counts the history once.
"""

from __future__ import annotations

import threading
from collections import deque
from datetime import datetime, timedelta

from jobs.models import Job, JobStatus
from jobs.store import JobStore

__all__ = ["RENDER_BUCKETS", "RenderTotals", "exposition"]

RENDER_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0)
RECENT = 50
"""``brass_rays_per_second`` is the throughput of the last this many succeeded jobs."""
_CLOCK_SKEW = timedelta(seconds=60)
_PAGE = 500


class RenderTotals:
    """Cumulative render statistics over every succeeded job in a store."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.bucket_counts = [0] * len(RENDER_BUCKETS)
        self.count = 0
        self.seconds_sum = 0.0
        self.rays_sum = 0
        self._recent: deque[tuple[float, int]] = deque(maxlen=RECENT)
        self._counted: dict[str, datetime] = {}  # succeeded job id -> created_at
        self._frontier: datetime | None = None  # scan down to here (None: everything)

    def _add(self, job: Job) -> None:
        stats = job.stats or {}
        seconds = float(stats.get("render_seconds") or 0.0)
        rays = int(stats.get("rays") or 0)
        self._counted[job.id] = job.created_at
        self.count += 1
        self.seconds_sum += seconds
        self.rays_sum += rays
        self._recent.append((seconds, rays))
        for i, bound in enumerate(RENDER_BUCKETS):
            if seconds <= bound:
                self.bucket_counts[i] += 1

    def update(self, store: JobStore) -> None:
        with self._lock:
            stop = self._frontier - _CLOCK_SKEW if self._frontier else None
            oldest_unfinished = newest = None
            cursor = None
            while True:
                jobs, cursor = store.list(limit=_PAGE, cursor=cursor, include_scene=False)
                for job in jobs:
                    if stop is not None and job.created_at < stop:
                        cursor = None
                        break
                    newest = newest or job.created_at
                    if not job.finished:
                        oldest_unfinished = job.created_at
                    elif job.status is JobStatus.SUCCEEDED and job.id not in self._counted:
                        self._add(job)
                if cursor is None:
                    break
            self._frontier = oldest_unfinished or newest or self._frontier
            if self._frontier is not None:
                horizon = self._frontier - 2 * _CLOCK_SKEW
                self._counted = {k: t for k, t in self._counted.items() if t >= horizon}

    @property
    def recent_rays_per_second(self) -> float:
        seconds = sum(s for s, _ in self._recent)
        return sum(r for _, r in self._recent) / seconds if seconds > 0 else 0.0


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _number(value: float) -> str:
    return repr(float(value)) if isinstance(value, float) else str(value)


def exposition(
    *,
    queue_depth: int,
    counts: dict[str, int],
    totals: RenderTotals,
    opencl_usable: bool,
    version: str,
) -> str:
    """The Prometheus text exposition format (version 0.0.4)."""
    out: list[str] = []

    def metric(name: str, kind: str, help_text: str, samples: list[tuple[str, dict, float]]):
        out.append(f"# HELP {name} {help_text}")
        out.append(f"# TYPE {name} {kind}")
        for suffix, labels, value in samples:
            text = ",".join(f'{k}="{_escape(str(v))}"' for k, v in labels.items())
            out.append(
                f"{name}{suffix}{{{text}}} {_number(value)}"
                if text
                else f"{name}{suffix} {_number(value)}"
            )

    metric("brass_build_info", "gauge", "Brass version.", [("", {"version": version}, 1)])
    metric("brass_queue_depth", "gauge", "Jobs waiting in the queue.", [("", {}, queue_depth)])
    metric(
        "brass_jobs",
        "gauge",
        "Jobs in the store, by state.",
        [("", {"state": s}, n) for s, n in sorted(counts.items())],
    )
    buckets = [
        ("_bucket", {"le": repr(b)}, n)
        for b, n in zip(RENDER_BUCKETS, totals.bucket_counts, strict=True)
    ]
    buckets.append(("_bucket", {"le": "+Inf"}, totals.count))
    metric(
        "brass_render_seconds",
        "histogram",
        "Render time of succeeded jobs (the renderer's whole call, kernel build included).",
        [*buckets, ("_sum", {}, totals.seconds_sum), ("_count", {}, totals.count)],
    )
    metric(
        "brass_rays",
        "counter",
        "Rays traced by succeeded jobs (primary samples, shadow and reflection rays).",
        [("_total", {}, totals.rays_sum)],
    )
    metric(
        "brass_rays_per_second",
        "gauge",
        f"Rays per render second over the last {RECENT} succeeded jobs.",
        [("", {}, totals.recent_rays_per_second)],
    )
    metric(
        "brass_opencl_device_usable",
        "gauge",
        "1 if an OpenCL device this server may use is present in the API process.",
        [("", {}, int(opencl_usable))],
    )
    return "\n".join(out) + "\n"
