"""Response shapes, for the OpenAPI document (the routes send ``Job.to_api()`` as is)."""

from __future__ import annotations

from http import HTTPStatus

from pydantic import BaseModel, Field

__all__ = [
    "PROBLEM_REF",
    "JobList",
    "JobOut",
    "ProblemOut",
    "WorkerList",
    "WorkerOut",
    "problem_responses",
]

PROBLEM_REF = "#/components/schemas/Problem"


class JobStats(BaseModel):
    render_seconds: float
    rays: int
    mrays_per_s: float
    device: str
    kernel: str


class JobLinks(BaseModel):
    self: str
    image: str


class JobOut(BaseModel):
    """A job, as shared/spec/api.md shows it."""

    id: str
    status: str = Field(description="queued | running | succeeded | failed | cancelled")
    progress: float = Field(ge=0, le=1)
    priority: int
    created_at: str
    started_at: str | None
    finished_at: str | None
    attempts: int
    error: str | None
    stats: JobStats | None
    links: JobLinks


class JobList(BaseModel):
    jobs: list[JobOut]
    next: str | None = Field(description="pass as ?cursor= for the next page; null on the last")


class WorkerOut(BaseModel):
    """A render worker process, as the registry knows it."""

    id: str = Field(description="host:pid:random, unique per process")
    host: str
    pid: int
    device: str | None = Field(description="its OpenCL device")
    state: str = Field(description="active | lost (silent past its lease) | stopped")
    healthy: bool = Field(description="false while its storage is not writable")
    problem: str | None = Field(description="why it is unhealthy, if it is")
    current_job: str | None = Field(description="the job it is rendering, if any")
    jobs_done: int = Field(description="jobs it has rendered to success")
    started_at: str
    last_heartbeat: str


class WorkerList(BaseModel):
    workers: list[WorkerOut]


class FieldErrorOut(BaseModel):
    path: str = Field(examples=["objects[3].radius"])
    message: str


class ProblemOut(BaseModel):
    """An RFC 9457 problem document (application/problem+json)."""

    type: str
    title: str
    status: int
    detail: str
    instance: str | None = None
    errors: list[FieldErrorOut] | None = None


def problem_responses(*statuses: int) -> dict:
    """OpenAPI ``responses`` entries for the given error statuses."""
    return {
        s: {
            "description": HTTPStatus(s).phrase,
            "content": {"application/problem+json": {"schema": {"$ref": PROBLEM_REF}}},
        }
        for s in statuses
    }
