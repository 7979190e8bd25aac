"""The job record, its states and the store's errors (shared by every backend)."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import UTC, datetime
from enum import StrEnum

__all__ = [
    "Claim",
    "ClaimRecord",
    "IdempotencyConflict",
    "InvalidCursor",
    "InvalidTransition",
    "Job",
    "JobNotFound",
    "JobStatus",
    "NoFrames",
    "QueueFull",
    "WorkerRecord",
    "FINISHED",
    "iso_utc",
]


class JobStatus(StrEnum):
    """A ``str`` enum: ``JobStatus.QUEUED == "queued"``."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


FINISHED = frozenset({JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED})
"""Terminal states: nothing changes a job in one of these (except image expiry)."""


class IdempotencyConflict(Exception):
    """The Idempotency-Key was used before with another request body."""


class JobNotFound(Exception):
    """No job with that id."""


class InvalidTransition(Exception):
    """The job's state does not allow the operation (e.g. cancelling a finished job)."""


class NoFrames(InvalidTransition):
    """A retry of only the failed frames (``?frames=failed``) of a job that has none."""


class InvalidCursor(ValueError):
    """A list cursor that this store did not hand out."""


class QueueFull(Exception):
    """``submit(max_queue=...)`` found ``depth`` jobs queued already (the API's 429)."""

    def __init__(self, depth: int, max_queue: int):
        super().__init__(f"the queue is full ({depth} jobs waiting, max_queue = {max_queue})")
        self.depth = depth
        self.max_queue = max_queue


def iso_utc(value: datetime | None) -> str | None:
    """``2026-12-13T22:00:00.123Z`` (UTC, millisecond precision), or None."""
    if value is None:
        return None
    return value.astimezone(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


@dataclass(frozen=True)
class Job:
    id: str
    status: JobStatus
    priority: int
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    attempts: int
    max_attempts: int
    progress: float
    error: str | None
    stats: dict | None
    scene: dict
    output_format: str
    idempotency_key: str | None
    body_sha256: str
    worker_id: str | None
    image_key: str | None
    expired: bool
    # farm controls (jobs.routing)
    name: str | None = None
    labels: dict[str, str] = field(default_factory=dict)
    requires: tuple[str, ...] = ()
    """The tags a worker must carry to run the job."""
    frames_total: int = 0  # a many-frame job's frames (0: a still)
    frames_done: int = 0  # and how many have succeeded

    @property
    def finished(self) -> bool:
        return self.status in FINISHED


@dataclass(frozen=True)
class Claim:
    """A worker's hold on one task of a running job (a frame, a tile or an assembly:
    :class:`jobs.tasks.Task`); ``attempt`` fences every write it makes."""

    job: Job
    attempt: int
    task: object | None = None


@dataclass(frozen=True)
class ClaimRecord:
    """One row of the claims log: every claim ever made, and how it ended."""

    job_id: str
    attempt: int
    worker_id: str
    claimed_at: datetime
    ended_at: datetime | None
    outcome: str | None
    """None while the claim holds; else succeeded, failed, cancelled, released or expired."""


@dataclass(frozen=True)
class WorkerRecord:
    """One worker process in the registry (``GET /v1/workers``)."""

    id: str
    host: str
    pid: int
    device: str | None
    started_at: datetime
    last_heartbeat: datetime
    current_job: str | None
    jobs_done: int
    state: str
    """active, lost (silent for longer than its lease) or stopped (cleanly)."""
    problem: str | None = None
    """Why the worker is unhealthy (e.g. its storage is not writable); None if healthy."""
    prewarm: dict | None = None
    """Its prewarm (:mod:`jobs.prewarm`): state, variants, seconds; None before it starts."""
    tags: tuple[str, ...] = ()
    """Its tags (jobs.routing): it runs only jobs that require none beyond these."""
