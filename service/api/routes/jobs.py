"""``/v1/jobs``: submit a scene, follow the job, fetch its image, cancel it."""

from __future__ import annotations

import hashlib
from typing import Annotated, Literal

from fastapi import APIRouter, Header, Path, Query, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from jobs.models import (
    IdempotencyConflict,
    InvalidCursor,
    InvalidTransition,
    Job,
    JobNotFound,
    JobStatus,
)
from kernels.image import FORMATS
from kernels.scene import FieldError, parse_scene
from service.api.deps import ImagesDep, SettingsDep, StoreDep
from service.problems import Problem
from service.schemas import JobList, JobOut, problem_responses

__all__ = ["read_body", "router"]

router = APIRouter(prefix="/jobs", tags=["jobs"])

ImageFormatName = Literal["png", "exr", "tiff", "jpg"]
JobId = Annotated[str, Path(description="the job's id")]
MAX_PRIORITY = 1_000_000

_SCENE_BODY = {
    "requestBody": {
        "required": True,
        "description": "A scene document (shared/spec/scene.md).",
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Scene"}}},
    }
}


def _is_json(content_type: str | None) -> bool:
    if not content_type:
        return False
    media = content_type.split(";", 1)[0].strip().lower()
    return media == "application/json" or (
        media.startswith("application/") and media.endswith("+json")
    )


async def read_body(request: Request, limit: int) -> bytes:
    """The request body, refused with 413 as soon as it is known to exceed ``limit`` bytes."""
    too_large = Problem(
        413,
        f"the scene document exceeds the limit of {limit} bytes (max_body_bytes)",
        type="body-too-large",
        title="Request body too large",
    )
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            declared_size = int(declared)
        except ValueError:
            raise Problem(400, "the Content-Length header is not a number") from None
        if declared_size > limit:
            raise too_large
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise too_large
        chunks.append(chunk)
    return b"".join(chunks)


def _job_out(request: Request, job: Job) -> JobOut:
    return JobOut.from_job(job, request.app)


def _not_found(job_id: str) -> Problem:
    return Problem(404, f"no job with id {job_id!r}", type="job-not-found", title="Job not found")


def _get(store, job_id: str) -> Job:
    try:
        return store.get(job_id)
    except JobNotFound:
        raise _not_found(job_id) from None


@router.post(
    "",
    status_code=202,
    response_model=JobOut,
    response_model_exclude_unset=True,
    responses={
        200: {
            "model": JobOut,
            "description": "The job an earlier request with this Idempotency-Key made",
        },
        **problem_responses(401, 413, 415, 422, 429),
    },
    openapi_extra=_SCENE_BODY,
)
async def submit_job(
    request: Request,
    response: Response,
    settings: SettingsDep,
    store: StoreDep,
    priority: Annotated[
        int, Query(ge=-MAX_PRIORITY, le=MAX_PRIORITY, description="higher runs first")
    ] = 0,
    idempotency_key: Annotated[
        str | None,
        Header(
            min_length=1, max_length=255, description="the same key and body return the same job"
        ),
    ] = None,
):
    """Submit a scene: it is validated, then queued (202, Location: the job)."""
    if not _is_json(request.headers.get("content-type")):
        raise Problem(
            415,
            "send the scene as JSON with 'Content-Type: application/json'",
            type="unsupported-media-type",
        )
    body = await read_body(request, settings.max_body_bytes)
    # Parsing a large mesh is CPU work: keep it off the event loop.
    scene = await run_in_threadpool(parse_scene, body, settings.scene_limits)
    depth = await run_in_threadpool(store.queue_depth)
    if depth >= settings.max_queue:
        raise Problem(
            429,
            f"the queue is full ({depth} jobs waiting, max_queue = {settings.max_queue}); "
            f"try again in {settings.retry_after_seconds} s",
            type="queue-full",
            title="Queue full",
            headers={"Retry-After": str(settings.retry_after_seconds)},
        )
    try:
        job, created = await run_in_threadpool(
            lambda: store.submit(
                scene.model_dump(mode="json"),
                output_format=scene.output.format,
                priority=priority,
                idempotency_key=idempotency_key,
                body_sha256=hashlib.sha256(body).hexdigest(),
                max_attempts=settings.max_attempts,
            )
        )
    except IdempotencyConflict:
        raise Problem(
            422,
            "this Idempotency-Key was already used with a different request body",
            type="idempotency-key-reused",
            title="Idempotency-Key reused",
        ) from None
    out = _job_out(request, job)
    response.status_code = 202 if created else 200
    response.headers["Location"] = out.links.self
    return out


@router.get(
    "",
    response_model=JobList,
    response_model_exclude_unset=True,
    responses=problem_responses(401, 422),
)
def list_jobs(
    request: Request,
    store: StoreDep,
    status: Annotated[JobStatus | None, Query(description="only jobs in this state")] = None,
    limit: Annotated[int, Query(ge=1, le=500, description="jobs per page")] = 50,
    cursor: Annotated[str | None, Query(description="the `next` of the previous page")] = None,
):
    """List jobs, newest first, a page at a time."""
    try:
        jobs, next_cursor = store.list(
            status=status, limit=limit, cursor=cursor, include_scene=False
        )
    except InvalidCursor as exc:
        raise Problem(
            422,
            f"cursor: {exc}",
            type="invalid-request",
            title="Invalid request parameters",
            errors=[FieldError("query.cursor", str(exc) or "not a cursor this server handed out")],
        ) from None
    return JobList(jobs=[_job_out(request, j) for j in jobs], next=next_cursor)


@router.get(
    "/{job_id}",
    response_model=JobOut,
    response_model_exclude_unset=True,
    responses=problem_responses(401, 404, 422),
)
def get_job(request: Request, job_id: JobId, store: StoreDep):
    """One job: its state, progress and render statistics."""
    return _job_out(request, _get(store, job_id))


@router.get(
    "/{job_id}/image",
    response_class=Response,
    responses={
        200: {
            "description": "The image, in the format asked for",
            "content": {f.content_type: {} for f in FORMATS.values()},
        },
        **problem_responses(401, 404, 409, 410, 422),
    },
)
def get_image(
    job_id: JobId,
    store: StoreDep,
    images: ImagesDep,
    format: Annotated[
        ImageFormatName | None,
        Query(description="converted on demand; default: the scene's output.format"),
    ] = None,
):
    """The rendered image (409 until the job has succeeded, 410 once expired)."""
    job = _get(store, job_id)
    if job.finished and job.status is not JobStatus.SUCCEEDED:
        reason = f": {job.error}" if job.error else ""
        raise Problem(
            409,
            f"job {job.id} ended {job.status.value}{reason}; it has no image",
            type="no-image",
            title="The job has no image",
        )
    if job.status is not JobStatus.SUCCEEDED:
        raise Problem(
            409,
            f"job {job.id} is {job.status.value}: its image exists once it has succeeded",
            type="image-not-ready",
            title="No image yet",
        )
    expired = Problem(
        410,
        f"the image of job {job.id} has expired and was deleted",
        type="image-expired",
        title="Image expired",
    )
    if job.expired or not job.image_key:
        raise expired
    fmt = format or job.output_format
    try:
        data = images.get_bytes(job.image_key, fmt)
    except FileNotFoundError:
        raise expired from None
    info = FORMATS[fmt]
    return Response(
        data,
        media_type=info.content_type,
        headers={"Content-Disposition": f'inline; filename="{job.id}{info.extension}"'},
    )


@router.delete(
    "/{job_id}",
    response_model=JobOut,
    response_model_exclude_unset=True,
    responses=problem_responses(401, 404, 409, 422),
)
def cancel_job(request: Request, job_id: JobId, store: StoreDep):
    """Cancel a job: a queued one never starts, a running one stops within a tile."""
    try:
        job = store.cancel(job_id)
    except JobNotFound:
        raise _not_found(job_id) from None
    except InvalidTransition:
        job = _get(store, job_id)
        raise Problem(
            409,
            f"job {job.id} is already {job.status.value}; a finished job is not changed",
            type="job-finished",
            title="Job already finished",
        ) from None
    return _job_out(request, job)
