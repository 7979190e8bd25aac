"""Farm controls on one job (api.md Revision 2): ``PATCH /v1/jobs/{id}`` changes its
priority, ``POST /v1/jobs/{id}/retry`` queues a failed or cancelled job again."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from starlette.concurrency import run_in_threadpool

from jobs.models import InvalidTransition, JobNotFound, NoFrames
from kernels.scene import FieldError
from service.api.deps import SettingsDep, StoreDep
from service.api.routes.jobs import (
    MAX_PRIORITY,
    JobId,
    _job_out,
    read_body,
    require_json,
)
from service.problems import Problem, job_not_found
from service.schemas import JobOut, problem_responses

__all__ = ["router"]

router = APIRouter(prefix="/jobs", tags=["jobs"])

MAX_PATCH_BYTES = 1024
"""A PATCH body is one small object; anything longer is refused (413)."""


class PriorityPatch(BaseModel):
    """The body of ``PATCH /v1/jobs/{id}``."""

    model_config = ConfigDict(extra="forbid")

    priority: int = Field(ge=-MAX_PRIORITY, le=MAX_PRIORITY, description="higher runs first")

    @field_validator("priority", mode="before")
    @classmethod
    def _integer(cls, value):
        """A JSON integer, as JSON Schema counts them (``5`` or ``5.0``); not ``"5"``,
        ``true`` or ``5.5``."""
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError("must be an integer, e.g. 10")
        return value


_PATCH_BODY = {
    "requestBody": {
        "required": True,
        "description": 'The new priority: {"priority": n}.',
        "content": {"application/json": {"schema": PriorityPatch.model_json_schema()}},
    }
}


async def _patch_body(request: Request) -> PriorityPatch:
    require_json(request, '{"priority": n}')
    body = await read_body(request, MAX_PATCH_BYTES, what="the PATCH body", setting="fixed")
    try:
        return PriorityPatch.model_validate_json(body)
    except ValidationError as exc:
        errors = [
            FieldError(".".join(["body", *(str(p) for p in e["loc"])]), e["msg"])
            for e in exc.errors(include_url=False)
        ]
        raise Problem(
            422,
            "; ".join(str(e) for e in errors) + ' (send {"priority": n})',
            type="invalid-request",
            title="Invalid request body",
            errors=errors,
        ) from None


@router.patch(
    "/{job_id}",
    response_model=JobOut,
    response_model_exclude_unset=True,
    responses=problem_responses(401, 404, 409, 413, 415, 422),
    openapi_extra=_PATCH_BODY,
)
async def set_priority(request: Request, job_id: JobId, store: StoreDep):
    """Change a queued or running job's priority (409 once it has finished)."""
    patch = await _patch_body(request)

    def change():
        try:
            return _job_out(request, store.set_priority(job_id, patch.priority))
        except JobNotFound:
            raise job_not_found(job_id) from None
        except InvalidTransition as exc:  # its message names the job's state
            raise Problem(
                409, str(exc), type="job-finished", title="Job already finished"
            ) from None

    return await run_in_threadpool(change)


@router.post(
    "/{job_id}/retry",
    response_model=JobOut,
    response_model_exclude_unset=True,
    responses=problem_responses(401, 404, 409, 422),
)
def retry_job(
    request: Request,
    job_id: JobId,
    store: StoreDep,
    settings: SettingsDep,
    frames: Annotated[
        Literal["failed"] | None,
        Query(description="failed: queue only the job's failed frames again"),
    ] = None,
):
    """Queue a failed or cancelled job again, with a new attempt budget (409 in any
    other state)."""
    try:
        job = store.retry(
            job_id, frames_only=frames == "failed", max_attempts=settings.max_attempts
        )
    except JobNotFound:
        raise job_not_found(job_id) from None
    except NoFrames as exc:
        raise Problem(
            409, str(exc), type="job-has-no-frames", title="The job has no frames"
        ) from None
    except InvalidTransition as exc:  # its message names the job's state
        raise Problem(
            409, str(exc), type="job-not-retryable", title="Job cannot be retried"
        ) from None
    return _job_out(request, job)
