"""``/v1/jobs``: submit a scene, follow the job, fetch its image, cancel it."""

from __future__ import annotations

import hashlib
import json
from typing import Annotated, Literal

from fastapi import APIRouter, Header, Path, Query, Request
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from jobs.assets import check_scene_assets
from jobs.models import (
    IdempotencyConflict,
    InvalidCursor,
    InvalidTransition,
    Job,
    JobNotFound,
    JobStatus,
    QueueFull,
)
from kernels.error_estimate import with_error_options
from kernels.formats import FORMAT_NAMES, FORMATS, normalize_format
from kernels.scene import FieldError, Scene, SceneError, parse_scene
from service.api import farm_params as farm
from service.api.deps import AssetsDep, ImagesDep, SettingsDep, StoreDep
from service.api.notify import NotifyUrl, check_notify_url
from service.api.routes.frames import ARCHIVES, VIDEOS, frames_answer, stored_bytes
from service.problems import Problem, body_too_large, job_not_found, scrub_paths
from service.schemas import JobList, JobOut, problem_responses

__all__ = ["read_body", "require_json", "router"]

router = APIRouter(prefix="/jobs", tags=["jobs"])

# Ids are uuid4 hex (jobs.queue). The pattern is for the document only: any other id
# is answered 404 like an unknown one, not 422.
JobId = Annotated[
    str,
    Path(
        description="the job's id: 32 lowercase hex digits, as POST /v1/jobs returns",
        json_schema_extra={"pattern": "^[0-9a-f]{32}$"},
    ),
]
MAX_PRIORITY = 1_000_000
# What normalize_format accepts (any case, leading dots), for the OpenAPI document;
# normalize_format stays the check, so that a refusal names the formats.
FORMAT_PATTERN = (
    r"^\.*(" + "|".join("".join(f"[{c}{c.upper()}]" for c in name) for name in FORMAT_NAMES) + ")$"
)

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


def require_json(request: Request, what: str) -> None:
    """415, saying to send ``what`` as JSON, unless the request's body is JSON."""
    if not _is_json(request.headers.get("content-type")):
        raise Problem(
            415,
            f"send {what} with 'Content-Type: application/json'",
            type="unsupported-media-type",
        )


async def read_body(
    request: Request, limit: int, *, what: str = "the scene document", setting="max_body_bytes"
) -> bytes:
    """The request body, refused with 413 as soon as it is known to exceed ``limit`` bytes."""
    too_large = body_too_large(what, limit, setting)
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
    """The job as the API shows it: its error without the server's paths (the server
    log has them); for a queued job no live worker can run, why."""
    out = JobOut.from_job(job, request.app, waiting=farm.waiting(request, job))
    if out.error:
        out = out.model_copy(update={"error": scrub_paths(out.error)})
    return out


def request_fingerprint(body: bytes, *, priority: int, farm: dict | None = None,
                        **options) -> str:  # fmt: skip
    """What an Idempotency-Key is compared on: the body and the query parameters, by
    value (``?priority=05`` is ``?priority=5``; ``farm``: the farm controls' parsed
    values; ``options``: other parameters, None where at their default). With every
    parameter at its default it is the body's SHA-256 alone, as for jobs stored before
    parameters counted."""
    params = {k: v for k, v in {"priority": priority, **(farm or {})}.items() if v}
    params.update((k, v) for k, v in options.items() if v is not None)
    digest = hashlib.sha256()
    if params:
        digest.update(json.dumps(params, sort_keys=True).encode() + b"\n")
    digest.update(body)
    return digest.hexdigest()


def _parse(body: bytes, limits) -> Scene:
    """``parse_scene``, with a document nested almost as deep as the stack allows (which
    json.loads takes but reporting its errors does not) refused like a deeper one."""
    try:
        return parse_scene(body, limits)
    except RecursionError:
        raise SceneError([FieldError("", "the JSON nests arrays or objects too deeply")]) from None


def _tiling(settings, tiled: bool) -> dict:
    """Frames: when a frame is split into tile tasks (docs/service.md, "Frames")."""
    return {
        "tile_pixel_samples": settings.tile_threshold,
        "tile_rows": settings.frame_tile_rows,
        "tiled": tiled,
    }


def _image_format(name: str | None) -> str | None:
    if name is None:
        return None
    try:
        return normalize_format(name)
    except ValueError as exc:
        raise Problem(
            422,
            f"format: {exc}",
            type="invalid-request",
            title="Invalid request parameters",
            errors=[FieldError("query.format", str(exc))],
        ) from None


def _get(store, job_id: str) -> Job:
    try:
        return store.get(job_id)
    except JobNotFound:
        raise job_not_found(job_id) from None


def _queue(
    store, settings, scene: Scene, fingerprint: str, priority: int, key: str | None, farm: dict,
    tiled: bool = False, notify_url: str | None = None,
):  # fmt: skip
    """Queue the job: ``(job, created)``; a full queue is 429, a reused key 422."""
    try:
        return store.submit(
            scene.model_dump(mode="json"),
            **_tiling(settings, tiled),
            output_format=scene.output.format,
            priority=priority,
            idempotency_key=key,
            body_sha256=fingerprint,
            max_attempts=settings.max_attempts,
            max_queue=settings.max_queue,
            **farm,
            notify_url=notify_url,
        )
    except QueueFull as exc:
        # The store checks the Idempotency-Key first: a replay is answered even when full.
        raise Problem(
            429,
            f"{exc}; try again in {settings.retry_after_seconds} s",
            type="queue-full",
            title="Queue full",
            headers={"Retry-After": str(settings.retry_after_seconds)},
        ) from None
    except IdempotencyConflict:
        raise Problem(
            422,
            "this Idempotency-Key was already used with a different request body or "
            "query parameters (priority, name, labels, requires, max_error, error_estimate)",
            type="idempotency-key-reused",
            title="Idempotency-Key reused",
        ) from None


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
    assets: AssetsDep,
    priority: Annotated[
        int, Query(ge=-MAX_PRIORITY, le=MAX_PRIORITY, description="higher runs first")
    ] = 0,
    tiled: Annotated[
        bool, Query(description="render each frame as tile tasks, whatever its size")
    ] = False,
    idempotency_key: Annotated[
        str | None,
        Header(
            min_length=1, max_length=255, description="the same key and body return the same job"
        ),
    ] = None,
    name: farm.NameQuery = None,
    labels: farm.LabelsQuery = None,
    requires: farm.RequiresQuery = None,
    notify_url: NotifyUrl = None,
    # error estimate (docs/service.md, "Error estimate")
    max_error: Annotated[
        float | None,
        Query(ge=0, le=1, description="share of pixels beyond 2/255 tolerated; over the "
              "fp32 estimate's 95 % bound the job is rendered in fp64 (overrides render.max_error)"),
    ] = None,
    error_estimate: Annotated[
        bool, Query(description="false: no error estimate for this job (unless it has a budget)")
    ] = True,
):  # fmt: skip
    """Submit a scene: it is validated, then queued (202, Location: the job)."""
    require_json(request, "the scene as JSON")
    job_farm = farm.submit_values(name, labels, requires)
    if notify_url is not None:
        await run_in_threadpool(check_notify_url, settings, notify_url)
    body = await read_body(request, settings.max_body_bytes)
    # Parsing a large mesh is CPU work: keep it off the event loop.
    scene = await run_in_threadpool(_parse, body, settings.scene_limits)
    # A mesh by asset must name a stored one; its size counts against the limits.
    await run_in_threadpool(check_scene_assets, scene, assets, settings.scene_limits)
    scene = with_error_options(scene, max_error, error_estimate)
    fingerprint = request_fingerprint(body, priority=priority,
                                      farm={**farm.fingerprint(job_farm), "tiled": tiled,
                                            "notify_url": notify_url},
                                      max_error=max_error,
                                      error_estimate=None if error_estimate else False)  # fmt: skip
    job, created = await run_in_threadpool(
        _queue, store, settings, scene,
        fingerprint,
        priority, idempotency_key, job_farm, tiled, notify_url,
    )  # fmt: skip
    out = await run_in_threadpool(_job_out, request, job)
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
    label: farm.LabelFilter = None,
    created_after: farm.TimeFilter = None,
    created_before: farm.TimeFilter = None,
):
    """List jobs, newest first, a page at a time; filtered by state, labels and
    creation time."""
    try:
        jobs, next_cursor = store.list(
            status=status, limit=limit, cursor=cursor, include_scene=False,
            **farm.list_filters(label, created_after, created_before),
        )  # fmt: skip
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
            "description": "The image, in the format asked for; of a many-frame job, an "
            "archive of every frame or a video",
            "content": {
                **{f.content_type: {} for f in FORMATS.values()},
                **{media: {} for media in ARCHIVES.values()},
                **{media: {} for media, _ in VIDEOS.values()},
            },
        },
        **problem_responses(401, 404, 409, 410, 413, 422, 501, 503),
    },
)
def get_image(
    job_id: JobId,
    settings: SettingsDep,
    store: StoreDep,
    images: ImagesDep,
    format: Annotated[
        str | None,
        Query(
            description="png, exr, tiff or jpg (also tif, jpeg, openexr), converted on "
            "demand; default: the scene's output.format. A many-frame job: each frame's "
            "format in the archive, or mp4 or webm for a video of the frames",
            examples=["png"],
            max_length=16,
            json_schema_extra={"pattern": "^(" + FORMAT_PATTERN[1:-1] + "|mp4|webm)$"},
        ),
    ] = None,
    archive: Annotated[
        Literal["zip", "tar"] | None,
        Query(description="a many-frame job's archive of its frames (default zip)"),
    ] = None,
):
    """The rendered image (409 until the job has succeeded, 410 once expired); of a
    many-frame job, an archive of all its frames (or a video)."""
    asked = None if format in VIDEOS else _image_format(format)
    job = _succeeded(store, job_id)
    frames = [f for f in store.frames(job.id) if f.frame is not None]
    if frames and not job.expired:
        return frames_answer(job, frames, images, settings, asked or format, archive)
    if format in VIDEOS or archive is not None:
        message = "video formats and archive= are for a many-frame job; this one is a still"
        raise Problem(
            422, f"query: {message}", type="invalid-request", title="Invalid request parameters",
            errors=[FieldError("query.format" if format in VIDEOS else "query.archive", message)],
        )  # fmt: skip
    fmt = asked or job.output_format
    data = _still_bytes(job, images, settings, fmt)
    info = FORMATS[fmt]
    return Response(
        data,
        media_type=info.content_type,
        headers={"Content-Disposition": f'inline; filename="{job.id}{info.extension}"'},
    )


def _succeeded(store, job_id: str) -> Job:
    """The job, if it has succeeded; else 409 saying why it has no image (yet)."""
    job = _get(store, job_id)
    if job.finished and job.status is not JobStatus.SUCCEEDED:
        reason = f": {scrub_paths(job.error)}" if job.error else ""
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
    return job


def _still_bytes(job: Job, images, settings, fmt: str) -> bytes:
    """A still job's image as ``fmt``: 410 once expired, 422 if too large to convert."""
    expired = Problem(
        410,
        f"the image of job {job.id} has expired and was deleted",
        type="image-expired",
        title="Image expired",
    )
    if job.expired or not job.image_key:
        raise expired
    return stored_bytes(images, settings, job.image_key, fmt, expired)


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
        raise job_not_found(job_id) from None
    except InvalidTransition:
        job = _get(store, job_id)
        raise Problem(
            409,
            f"job {job.id} is already {job.status.value}; a finished job is not changed",
            type="job-finished",
            title="Job already finished",
        ) from None
    return _job_out(request, job)
