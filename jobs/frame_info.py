"""The frames of a job, read from its tasks: what ``GET /v1/jobs/{id}/frames``
lists, and a frame's live preview rows (:mod:`jobs.preview`)."""

from __future__ import annotations

from dataclasses import dataclass

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from jobs.models import JobStatus
from jobs.schema import tasks as tasks_t
from jobs.tasks import TASK_COLUMNS, of_frame

__all__ = ["FrameInfo", "frame_list", "frame_previews"]

_Q, _R, _S = JobStatus.QUEUED.value, JobStatus.RUNNING.value, JobStatus.SUCCEEDED.value
_F, _C = JobStatus.FAILED.value, JobStatus.CANCELLED.value


@dataclass(frozen=True)
class FrameInfo:
    """One frame of a job as ``GET /v1/jobs/{id}/frames`` lists it."""

    frame: int | None
    status: str
    progress: float
    attempts: int
    image_key: str | None
    error: str | None
    stats: dict | None


def frame_list(conn: Connection, job_id: str) -> list[FrameInfo]:
    """The frames of ``job_id`` in order, each from its tasks: a tiled frame is
    succeeded when assembled, failed or cancelled as its first such tile, running
    while any of its tasks runs or is done."""
    t = tasks_t.c
    rows = conn.execute(sa.select(*TASK_COLUMNS).where(t.job_id == job_id).order_by(t.n)).all()
    by_frame: dict = {}
    for r in rows:
        by_frame.setdefault(r.frame, []).append(r)
    return [_frame_info(frame, parts) for frame, parts in by_frame.items()]


def frame_previews(conn: Connection, job_id: str, frame: int | None) -> list:
    """The ``preview`` column of the render tasks of ``frame``, top to bottom."""
    t = tasks_t.c
    stmt = sa.select(t.preview).where(of_frame(job_id, frame), t.kind == "render")
    return list(conn.execute(stmt.order_by(t.n)).scalars())


def _frame_info(frame, parts) -> FrameInfo:
    renders = [p for p in parts if p.kind == "render"]
    final = next((p for p in parts if p.kind == "assemble"), renders[0])
    statuses = {p.status for p in parts}
    if final.status == _S:
        status = _S
    elif bad := statuses & {_F, _C}:
        status = _F if _F in bad else _C
    elif statuses & {_R, _S}:
        status = _R
    else:
        status = _Q
    done = sum(1.0 if p.status == _S else p.progress if p.status == _R else 0.0 for p in renders)
    return FrameInfo(
        frame=frame,
        status=status,
        progress=1.0 if status == _S else done / len(renders),
        attempts=sum(p.claims for p in parts),
        image_key=final.image_key if status == _S else None,
        error=next((p.error for p in parts if p.error), None),
        stats=final.stats,
    )
