"""The API's response bodies: the routes return these models, and OpenAPI shows them.

The job's links are made here, in the service layer, from the routes' own paths
(:class:`JobOut.from_job` takes the app or router that mounts them), so a change
of prefix cannot leave a stale URL in a job.
"""

from __future__ import annotations

import dataclasses
from http import HTTPStatus
from typing import Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field

from jobs.models import Job, JobStatus, WorkerRecord, iso_utc

__all__ = [
    "PROBLEM_REF",
    "FrameList",
    "FrameOut",
    "HealthOut",
    "JobList",
    "JobOut",
    "JobStats",
    "PrewarmOut",
    "ProblemOut",
    "WorkerList",
    "WorkerOut",
    "problem_responses",
]

PROBLEM_REF = "#/components/schemas/Problem"


class JobStats(BaseModel):
    """The renderer's statistics of a succeeded job (``kernels.render.RenderResult.stats``).

    Every key the renderer emits is listed; each is optional, since a job's stats are
    what its worker wrote, and the routes leave absent keys out rather than send
    ``null`` (``response_model_exclude_unset``). Keys the renderer adds later (error
    estimates, say) pass through as they are."""

    model_config = ConfigDict(extra="allow")

    render_seconds: float | None = Field(None, description="the whole render call")
    build_seconds: float | None = Field(
        None, description="scene packing and program build (or cache hit)"
    )
    bvh_seconds: float | None = Field(None, description="BVH build")
    kernel_seconds: float | None = Field(None, description="the kernel's tiles and the read-back")
    program_built: bool | None = Field(None, description="this render compiled its program")
    program: Literal["memory", "disk", "store", "built"] | None = Field(
        None,
        description="where its program came from: this process, this host's binary, "
        "the job store's (another host built it), or compiled",
    )
    rays: int | None = Field(None, description="camera rays: width × height × samples_per_pixel")
    mrays_per_s: float | None = Field(None, description="rays / render_seconds / 10⁶")
    device: str | None = Field(None, description="the OpenCL device")
    kernel: str | None = Field(
        None, description="the kernel variant, e.g. 'spheres=1 planes=0 ... fp32'"
    )


class JobLinks(BaseModel):
    self: str
    image: str


class RoutePaths(Protocol):
    """What :meth:`JobOut.from_job` needs of an app or router: Starlette's ``url_path_for``."""

    def url_path_for(self, name: str, /, **path_params: str) -> str: ...


class Waiting(BaseModel):
    reason: str = Field(description="why no live worker can run the job, and what to start")


class FrameCount(BaseModel):
    done: int = Field(ge=0, description="frames that have succeeded")
    total: int = Field(ge=1, description="the job's frames")


class JobOut(BaseModel):
    """A job, as shared/spec/api.md shows it. The farm controls' fields (``name``,
    ``labels``, ``requires``, ``waiting``) and a many-frame job's ``frames`` are sent
    only when the job has them."""

    id: str
    status: JobStatus
    progress: float = Field(ge=0, le=1)
    priority: int
    created_at: str
    started_at: str | None
    finished_at: str | None
    attempts: int
    error: str | None
    stats: JobStats | None
    links: JobLinks
    # farm controls (docs/service.md "Farm controls")
    name: str | None = Field(None, description="the name given at submission")
    labels: dict[str, str] | None = Field(None, description="the key=value labels")
    requires: list[str] | None = Field(None, description="tags a worker must carry to run it")
    waiting: Waiting | None = Field(
        None, description="a queued job that no live worker can run: why (absent otherwise)"
    )
    frames: FrameCount | None = Field(
        None, description="a many-frame job's frames done and in all (absent for a still)"
    )

    @classmethod
    def from_job(cls, job: Job, paths: RoutePaths, *, waiting: str | None = None) -> JobOut:
        """The job's JSON; its links are the paths of the ``get_job`` and
        ``get_image`` routes of ``paths`` (the app, or a router that holds them);
        ``waiting``: why no live worker can run it (:func:`jobs.routing.waiting_reason`)."""
        farm = {"name": job.name, "labels": job.labels, "requires": list(job.requires)}
        farm = {k: v for k, v in farm.items() if v}
        if waiting:
            farm["waiting"] = Waiting(reason=waiting)
        if job.frames_total:
            farm["frames"] = FrameCount(done=job.frames_done, total=job.frames_total)
        return cls(
            **farm,
            id=job.id,
            status=job.status,
            progress=job.progress,
            priority=job.priority,
            created_at=iso_utc(job.created_at),
            started_at=iso_utc(job.started_at),
            finished_at=iso_utc(job.finished_at),
            attempts=job.attempts,
            error=job.error,
            stats=job.stats,
            links=JobLinks(
                self=str(paths.url_path_for("get_job", job_id=job.id)),
                image=str(paths.url_path_for("get_image", job_id=job.id)),
            ),
        )


class JobList(BaseModel):
    jobs: list[JobOut]
    next: str | None = Field(description="pass as ?cursor= for the next page; null on the last")


class FrameLinks(BaseModel):
    image: str | None = Field(description="the frame's image, once it has succeeded")


class FrameOut(BaseModel):
    """One frame of a job (``GET /v1/jobs/{id}/frames``): rendered, retried and
    stored on its own; a frame in tiles is done once they are assembled."""

    frame: int | None = Field(description="its number, frames.start..frames.end; null: a still")
    status: JobStatus
    progress: float = Field(ge=0, le=1)
    attempts: int = Field(description="claims of its tasks so far")
    error: str | None
    stats: JobStats | None
    links: FrameLinks


class FrameList(BaseModel):
    job: str = Field(description="the job's id")
    frames: list[FrameOut]


class PrewarmOut(BaseModel):
    """A worker's prewarm of the kernel variants it will likely need (jobs.prewarm)."""

    state: Literal["running", "done", "failed"]
    variants: int = Field(description="variants ready so far")
    seconds: float = Field(description="time since the prewarm started")


class WorkerOut(BaseModel):
    """A render worker process, as the registry knows it."""

    id: str = Field(description="host:pid:random, unique per process")
    host: str
    pid: int
    device: str | None = Field(description="its OpenCL device")
    state: Literal["active", "lost", "stopped"] = Field(
        description="lost: silent for longer than its lease (its job is taken up again)"
    )
    healthy: bool = Field(description="false while its storage is not writable")
    problem: str | None = Field(description="why it is unhealthy (its storage), if it is")
    current_job: str | None = Field(description="the job it is rendering, if any")
    jobs_done: int = Field(description="jobs it has rendered to success")
    prewarm: PrewarmOut | None = Field(None, description="none before its prewarm starts")
    started_at: str
    last_heartbeat: str
    tags: list[str] = Field([], description="it runs only jobs requiring none beyond these")

    @classmethod
    def from_record(cls, w: WorkerRecord) -> WorkerOut:
        data = dataclasses.asdict(w)
        data.update(started_at=iso_utc(w.started_at), last_heartbeat=iso_utc(w.last_heartbeat))
        data["healthy"] = w.problem is None
        return cls.model_validate(data)


class WorkerList(BaseModel):
    workers: list[WorkerOut]


class HealthOut(BaseModel):
    """``GET /healthz``: 200 when the job store answers and local storage is writable,
    503 (the same shape) when not."""

    model_config = ConfigDict(extra="allow")

    status: Literal["ok", "error"]
    version: str
    database: str = Field(description="ok, or the error the job store raised")
    queue_depth: int | None = None
    opencl: dict = Field(description="usable (bool), devices, device_setting, error")
    storage: str = Field(
        "ok", description="ok, or which directory is not writable or full (then 503)"
    )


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
