"""``/v1/workers``: the render workers that share this server's job store."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query

from service.api.deps import StoreDep
from service.schemas import WorkerList, WorkerOut, problem_responses

__all__ = ["router"]

router = APIRouter(prefix="/workers", tags=["workers"])


@router.get("", response_model=WorkerList, responses=problem_responses(401, 422))
def list_workers(
    store: StoreDep,
    state: Annotated[
        Literal["active", "lost", "stopped"] | None, Query(description="only workers in this state")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=500, description="at most this many")] = 100,
):
    """Every worker process on this job store, on any host, most recently started first:
    host, pid, device, state, current job, jobs done, its prewarm and last heartbeat.
    A worker silent for longer than its lease is ``lost`` (its job is taken up
    again)."""
    workers = store.workers(state=state, limit=limit)
    return WorkerList(workers=[WorkerOut.from_record(w) for w in workers])
