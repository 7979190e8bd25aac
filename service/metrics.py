"""Prometheus metrics (``prometheus_client``), read from the job store (the workers
are other processes).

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

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily

from jobs.models import Job, JobStatus
from jobs.store import JobStore

__all__ = ["RENDER_BUCKETS", "RenderTotals", "StoreCollector", "exposition", "metrics_registry"]

RENDER_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0)
RECENT = 50
"""``brass_rays_per_second`` is the throughput of the last this many succeeded jobs."""
_CLOCK_SKEW = timedelta(seconds=60)
_PAGE = 500


class RenderTotals:
    """Cumulative render statistics over every succeeded job in a store."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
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
        with self.lock:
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


class StoreCollector:
    """A ``prometheus_client`` collector over one app's job store and render totals.

    Each scrape asks the store afresh (the workers are other processes), so the
    metrics are built as families at collect time, not kept in live metric objects."""

    def __init__(self, store: JobStore, totals: RenderTotals, opencl_usable, version: str):
        self.store = store
        self.totals = totals
        self.opencl_usable = opencl_usable  # () -> bool, asked at each scrape
        self.version = version

    def collect(self):
        totals = self.totals
        totals.update(self.store)
        info = GaugeMetricFamily("brass_build_info", "Brass version.", labels=["version"])
        info.add_metric([self.version], 1)
        yield info
        yield GaugeMetricFamily(
            "brass_queue_depth", "Jobs waiting in the queue.", value=self.store.queue_depth()
        )
        jobs = GaugeMetricFamily("brass_jobs", "Jobs in the store, by state.", labels=["state"])
        for state, n in sorted(self.store.counts().items()):
            jobs.add_metric([state], n)
        yield jobs
        with totals.lock:
            buckets = [
                (repr(b), n) for b, n in zip(RENDER_BUCKETS, totals.bucket_counts, strict=True)
            ]
            buckets.append(("+Inf", totals.count))
            seconds_sum, rays_sum = totals.seconds_sum, totals.rays_sum
            recent = totals.recent_rays_per_second
        render = HistogramMetricFamily(
            "brass_render_seconds",
            "Render time of succeeded jobs (the renderer's whole call, kernel build included).",
        )
        render.add_metric([], buckets, sum_value=seconds_sum)
        yield render
        yield CounterMetricFamily(
            "brass_rays",
            "Camera rays (width x height x samples per pixel) of succeeded jobs; "
            "shadow and reflection rays are not counted.",
            value=rays_sum,
        )
        yield GaugeMetricFamily(
            "brass_rays_per_second",
            f"Camera rays per render second over the last {RECENT} succeeded jobs.",
            value=recent,
        )
        yield GaugeMetricFamily(
            "brass_opencl_device_usable",
            "1 if an OpenCL device this server may use is present in the API process.",
            value=int(self.opencl_usable()),
        )


def metrics_registry(collector: StoreCollector) -> CollectorRegistry:
    """A registry of its own per app (the global one would mix apps, e.g. in tests)."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(collector)
    return registry


def exposition(registry: CollectorRegistry) -> bytes:
    """The Prometheus text exposition format (version 0.0.4)."""
    return generate_latest(registry)
