"""Frames and tiles as tasks: what a worker claims, leases, fences and finishes.

Every job submitted has one or more rows in ``tasks`` (:func:`plan`): a still,
untiled scene exactly one; an animation one per frame; a frame above the tile
threshold one ``render`` task per band of rows (a tile) and one ``assemble`` task
that waits until every tile of the frame has succeeded. One claim path serves them
all (:func:`claim_task`): the next queued task of the highest-priority, oldest job
that is not finished.

The fencing token of a claim is the job's claim counter (``jobs.attempts``), bumped
by every claim of any of its tasks and kept in ``tasks.attempt``: ``(job_id,
attempt)`` names one claim of one task, as the claims log does, so every write a
worker makes (heartbeat, complete, fail, release, defer) names it and changes a task
only while that task is still ``running`` under it (:func:`owned`).

Each task has its own lease and retry count: ``claims - releases`` lost claims
against the job's ``max_attempts``. The job row holds the aggregate (status,
progress, image, stats), rewritten by :func:`settle` in the same transaction as
each task transition. Locks are always taken task rows first, then the job row, so
claims, heartbeats, finishes and cancels of one job never deadlock.

State changes happen in one function each (:func:`claim_task` / :func:`start`,
:func:`heartbeat`, :func:`finish`, :func:`expire`, :func:`cancel_tasks`), then
:func:`settle`.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from jobs.models import JobStatus
from jobs.routing import claimable_clause
from jobs.schema import jobs as jobs_t
from jobs.schema import tasks as tasks_t

__all__ = [
    "Task",
    "claim_task",
    "frames_done",
    "of_frame",
    "owned",
    "plan",
    "settle",
    "task_of",
    "total_stats",
]

_Q, _R, _S = JobStatus.QUEUED.value, JobStatus.RUNNING.value, JobStatus.SUCCEEDED.value
_F, _C, _W = JobStatus.FAILED.value, JobStatus.CANCELLED.value, "waiting"
UNFINISHED = (_Q, _R, _W)
TILE_ALIGN = 16
"""Tile bands start on a multiple of this many rows (every kernel block height)."""


@dataclass(frozen=True)
class Task:
    """One task row (see :mod:`jobs.schema`)."""

    job_id: str
    n: int
    kind: str
    frame: int | None
    y0: int | None
    y1: int | None
    status: str
    attempt: int
    image_key: str | None = None
    stats: dict | None = None

    @property
    def rows(self) -> tuple[int, int] | None:
        """A tile's rows ``(y0, y1)``; None for a whole frame."""
        return None if self.y0 is None else (self.y0, self.y1)

    def metadata(self) -> dict:
        """What the stored image says of its task: the frame, a tile's rows."""
        out: dict = {}
        if self.frame is not None:
            out["brass:frame"] = self.frame
        if self.rows is not None:
            out["brass:rows"] = f"{self.y0}-{self.y1}"
        return out


# Every column but the preview blob, which only GET /v1/jobs/{id}/preview reads.
TASK_COLUMNS = [c for c in tasks_t.c if c.name != "preview"]
# A frame's final task: its untiled render, or the assembly of its tiles.
_FINAL = sa.or_(
    tasks_t.c.kind == "assemble", sa.and_(tasks_t.c.kind == "render", tasks_t.c.y0.is_(None))
)


def of_frame(job_id: str, frame: int | None):
    """The WHERE clause of the tasks of ``job_id``'s ``frame`` (None: a still's)."""
    t = tasks_t.c
    return sa.and_(t.job_id == job_id, t.frame.is_(None) if frame is None else t.frame == frame)


def _task(row) -> Task:
    m = row._mapping
    return Task(**{k: m[k] for k in Task.__dataclass_fields__})


def frame_numbers(scene: dict) -> list[int]:
    """The frame numbers of a validated scene document (its ``frames``: start, end,
    step, as scene.md defines them); [] for a still one."""
    frames = scene.get("frames")
    if not frames:
        return []
    return list(range(int(frames["start"]), int(frames["end"]) + 1, int(frames.get("step", 1))))


def plan(
    scene: dict, *, tile_pixel_samples: int | None, tile_rows: int, tiled: bool = False
) -> list[dict]:
    """The task rows of a new job (without ``job_id``): one ``render`` task per
    frame, or, for a frame of more than ``tile_pixel_samples`` pixels × samples (or
    every frame when ``tiled``), one per band of ``tile_rows`` rows and an
    ``assemble`` task waiting for them. ``scene`` is a validated document."""
    width, height = int(scene["camera"]["width"]), int(scene["camera"]["height"])
    spp = int(scene.get("render", {}).get("samples_per_pixel", 1))
    big = tile_pixel_samples is not None and width * height * spp > tile_pixel_samples
    rows = max(TILE_ALIGN, -(-int(tile_rows) // TILE_ALIGN) * TILE_ALIGN)
    split = (tiled or big) and height > rows
    out: list[dict] = []
    for frame in frame_numbers(scene) or [None]:
        whole = {"frame": frame, "y0": None, "y1": None}
        if not split:
            out.append({"kind": "render", **whole, "status": _Q})
            continue
        for y0 in range(0, height, rows):
            band = {"y0": y0, "y1": min(height, y0 + rows)}
            out.append({"kind": "render", "frame": frame, **band, "status": _Q})
        out.append({"kind": "assemble", **whole, "status": _W})
    return [{"n": i, **row} for i, row in enumerate(out)]


def owned(job_id: str, attempt: int):
    """The WHERE clause of every fenced write: the task ``attempt`` claimed is still
    running under it."""
    t = tasks_t.c
    return sa.and_(t.job_id == job_id, t.attempt == attempt, t.status == _R)


def task_of(conn: Connection, job_id: str, attempt: int) -> Task | None:
    """The task claim ``(job_id, attempt)`` holds, if it still runs."""
    row = conn.execute(sa.select(*TASK_COLUMNS).where(owned(job_id, attempt))).first()
    return None if row is None else _task(row)


def lock_job(conn: Connection, job_id: str):
    """Lock the job row (after any task rows: the lock order) and read it."""
    return conn.execute(
        sa.select(jobs_t.c.seq, jobs_t.c.status, jobs_t.c.attempts, jobs_t.c.max_attempts)
        .where(jobs_t.c.id == job_id)
        .with_for_update(key_share=True)  # FOR NO KEY UPDATE: image inserts' FK checks pass
    ).one()


def claim_task(db, conn: Connection, now: datetime, *, tags: tuple[str, ...] = ()):
    """THE claim query: lock the next claimable task (queued, past its back-off, of a
    job not finished that a worker carrying ``tags`` may run
    (:func:`jobs.routing.claimable_clause`); by the job's priority, then age, then the
    task's place) and return ``(seq, job_id)``, or None. Skips tasks other claims hold
    locked (PostgreSQL's ``FOR UPDATE OF tasks SKIP LOCKED``; SQLite holds the write
    lock)."""
    t, j = tasks_t.c, jobs_t.c
    stmt = (
        sa.select(t.seq, t.job_id)
        .select_from(tasks_t.join(jobs_t, j.id == t.job_id))
        .where(
            t.status == _Q,
            j.status.in_((_Q, _R)),
            sa.or_(t.not_before.is_(None), t.not_before <= now),
            claimable_clause(tags),
        )
        .order_by(j.priority.desc(), j.seq, t.n)
        .limit(1)
    )
    if db.backend.name == "postgresql":
        stmt = stmt.with_for_update(skip_locked=True, of=tasks_t)
    return conn.execute(stmt).first()


def start(conn: Connection, seq: int, job_id: str, worker_id: str, now, lease_seconds) -> int:
    """Claim the locked task ``seq`` for ``worker_id``: bump the job's claim counter
    and make it the task's attempt. Returns the attempt."""
    attempt = lock_job(conn, job_id).attempts + 1
    lease = now + timedelta(seconds=lease_seconds)
    conn.execute(
        tasks_t.update()
        .where(tasks_t.c.seq == seq)
        .values(
            status=_R,
            attempt=attempt,
            claims=tasks_t.c.claims + 1,
            worker_id=worker_id,
            started_at=now,
            lease_expires_at=lease,
            progress=0.0,
        )
    )
    conn.execute(
        jobs_t.update()
        .where(jobs_t.c.id == job_id)
        .values(
            status=_R,
            attempts=attempt,
            worker_id=worker_id,
            started_at=sa.func.coalesce(jobs_t.c.started_at, now),
            heartbeat_at=now,
            lease_expires_at=lease,
        )
    )
    return attempt


def heartbeat(
    conn, job_id: str, attempt: int, progress: float, now, lease_seconds, preview=None
) -> bool:
    """Record a running task's progress (and ``preview``, unless None) and extend its
    lease, and the job's aggregate progress; False if ``attempt`` no longer holds it.
    The caller holds the task's lock, then the job's."""
    locked = conn.execute(
        sa.select(tasks_t.c.seq).where(owned(job_id, attempt)).with_for_update()
    ).first()
    if locked is None:
        return False
    lease = now + timedelta(seconds=lease_seconds)
    values = {"progress": min(max(float(progress), 0.0), 1.0), "lease_expires_at": lease}
    if preview is not None:
        values["preview"] = preview
    conn.execute(tasks_t.update().where(tasks_t.c.seq == locked.seq).values(**values))
    conn.execute(
        jobs_t.update()
        .where(jobs_t.c.id == job_id)
        .values(heartbeat_at=now, lease_expires_at=lease, progress=_progress(conn, job_id))
    )
    return True


def finish(conn, job_id: str, attempt: int, status: str, now, **values) -> Task | None:
    """End the running task of claim ``(job_id, attempt)`` as ``status`` (queued for
    a release or a deferral) with ``values``; the task as it was, or None if the
    attempt no longer holds it. The caller then calls :func:`settle`."""
    row = conn.execute(
        sa.select(*TASK_COLUMNS).where(owned(job_id, attempt)).with_for_update()
    ).first()
    if row is None:
        return None
    done = {"finished_at": now} if status in (_S, _F) else {"started_at": None}
    if status == _Q:
        values = {"worker_id": None, "progress": 0.0, "preview": None, **values}
    conn.execute(
        tasks_t.update()
        .where(tasks_t.c.seq == row.seq)
        .values(status=status, lease_expires_at=None, **done, **values)
    )
    return _task(row)


def release_values() -> dict:
    """A task handed back without using one of its retries."""
    return {"releases": tasks_t.c.releases + 1}


def expire(conn, now: datetime, lock_rows) -> list:
    """Take up every running task whose lease ran out (locked with ``lock_rows``,
    skipping those being written): back to queued, or failed once it has lost
    ``max_attempts`` claims. The rows (job_id, attempt, failed error or None), for the
    caller to end their claims and :func:`settle` their jobs."""
    t = tasks_t.c
    rows = conn.execute(
        lock_rows(
            sa.select(
                t.seq, t.job_id, t.attempt, t.claims, t.releases, t.worker_id, t.frame,
                t.lease_expires_at, jobs_t.c.max_attempts,
            )
            .select_from(tasks_t.join(jobs_t, jobs_t.c.id == t.job_id))
            .where(t.status == _R, t.lease_expires_at < now)
        )
    ).all()  # fmt: skip
    out = []
    for r in rows:
        lost = r.claims - r.releases
        error = None if lost < r.max_attempts else _expired_error(r, lost)
        status = _Q if error is None else _F
        finish(conn, r.job_id, r.attempt, status, now, error=error)
        out.append((r.job_id, r.attempt, error))
    return out


def _expired_error(r, lost: int) -> str:
    which = "" if r.frame is None else f"frame {r.frame}: "
    return (
        f"{which}the lease expired {lost} time(s), max_attempts={r.max_attempts}: "
        f"the worker died, hung or lost its device (last worker "
        f"{r.worker_id}, attempt {r.attempt}, lease expired at "
        f"{r.lease_expires_at.isoformat()})"
    )


def lock_unfinished(conn: Connection, job_id: str, *, skip_locked: bool = False) -> list:
    """Lock the unfinished tasks of ``job_id`` in order (before the job row: the lock
    order). ``skip_locked``: leave those another transaction holds (a failing task's
    siblings: two failing at once must not wait on each other)."""
    t = tasks_t.c
    stmt = sa.select(t.seq, t.status, t.attempt).where(t.job_id == job_id, t.status.in_(UNFINISHED))
    return conn.execute(stmt.order_by(t.seq).with_for_update(skip_locked=skip_locked)).all()


def cancel_tasks(conn: Connection, job_id: str, now: datetime, *, skip_locked=False) -> list[int]:
    """Mark the unfinished tasks of ``job_id`` cancelled (see :func:`lock_unfinished`);
    the attempts of those that were running, for the caller to end their claims."""
    t = tasks_t.c
    rows = lock_unfinished(conn, job_id, skip_locked=skip_locked)
    if rows:
        conn.execute(
            tasks_t.update()
            .where(t.seq.in_([r.seq for r in rows]))
            .values(status=_C, lease_expires_at=None, finished_at=now)
        )
    return [r.attempt for r in rows if r.status == _R]


def requeue(conn: Connection, job_id: str, *, keep_succeeded: bool) -> int:
    """Queue a finished job's tasks again, each with a fresh retry budget: every task
    (a whole retry), or with ``keep_succeeded`` only those that did not succeed (the
    failed frames and the siblings their failure cancelled: a frame that succeeded
    keeps its image). An assembly waits again for its tiles unless they all
    succeeded. The images of tasks queued again are left to the image sweep (their
    keys are cleared, so they are orphans). Returns how many tasks were queued."""
    t = tasks_t.c
    where = [t.job_id == job_id]
    if keep_succeeded:
        where.append(t.status != _S)
    fresh = {
        "claims": 0, "releases": 0, "worker_id": None, "progress": 0.0,
        "lease_expires_at": None, "not_before": None, "started_at": None,
        "finished_at": None, "image_key": None, "stats": None, "error": None,
        "preview": None,
    }  # fmt: skip
    status = sa.case((t.kind == "assemble", _W), else_=_Q)
    count = conn.execute(tasks_t.update().where(*where).values(status=status, **fresh)).rowcount
    for frame in conn.execute(
        sa.select(t.frame).where(t.job_id == job_id, t.kind == "assemble", t.status == _W)
    ).scalars():
        ready_assembly(conn, job_id, frame)
    return count


def ready_assembly(conn: Connection, job_id: str, frame: int | None) -> bool:
    """If every tile of ``frame`` has succeeded, queue its waiting assemble task.
    Called with the job row locked (so the last two tiles cannot both miss it)."""
    t = tasks_t.c
    left = conn.execute(
        sa.select(sa.func.count())
        .select_from(tasks_t)
        .where(of_frame(job_id, frame), t.kind == "render", t.status != _S)
    ).scalar_one()
    if left:
        return False
    return bool(
        conn.execute(
            tasks_t.update()
            .where(of_frame(job_id, frame), t.kind == "assemble", t.status == _W)
            .values(status=_Q)
        ).rowcount
    )


def _progress(conn: Connection, job_id: str) -> float:
    """Done render tasks plus the fractions of running ones, over all render tasks."""
    t = tasks_t.c
    done = sa.case((t.status == _S, 1.0), (t.status == _R, t.progress), else_=0.0)
    total, count = conn.execute(
        sa.select(sa.func.coalesce(sa.func.sum(done), 0.0), sa.func.count()).where(
            t.job_id == job_id, t.kind == "render"
        )
    ).one()
    return min(1.0, float(total) / count) if count else 0.0


def frames_done(conn: Connection, job_id: str) -> int:
    """How many of a many-frame job's frames have succeeded (0 for a still)."""
    t = tasks_t.c
    stmt = sa.select(sa.func.count()).where(
        t.job_id == job_id, t.frame.is_not(None), t.status == _S, _FINAL
    )
    return conn.execute(stmt).scalar_one()


def settle(conn: Connection, job_id: str, now: datetime, **job_values) -> str:
    """Rewrite the job row from its tasks (with the job row locked), plus
    ``job_values``; the job's new status. Succeeded once every frame's final task
    (an untiled render, or the assembly) has; failed once any task has; running
    while any task runs or is done; else queued (nothing of it started)."""
    t = tasks_t.c
    rows = conn.execute(
        sa.select(t.status, t.frame, t.image_key, t.stats, t.error, _FINAL.label("final"))
        .where(t.job_id == job_id)
        .order_by(t.n)
    ).all()
    statuses = {r.status for r in rows}
    finals = [r for r in rows if r.final]
    done = sum(1 for r in finals if r.status == _S and r.frame is not None)
    values: dict = {"frames_done": done}
    if _F in statuses:
        error = next(r.error for r in rows if r.status == _F)
        values |= {"status": _F, "finished_at": now, "error": error, "lease_expires_at": None}
    elif finals and all(r.status == _S for r in finals):
        single = finals[0] if len(finals) == 1 else None
        values |= {
            "status": _S,
            "finished_at": now,
            "progress": 1.0,
            "error": None,
            "lease_expires_at": None,
            "image_key": single.image_key if single else None,
            "stats": single.stats if single else total_stats([r.stats for r in finals]),
        }
    elif statuses & {_R, _S}:
        values |= {"status": _R, "progress": _progress(conn, job_id)}
    else:
        values |= {"status": _Q, "started_at": None, "worker_id": None, "progress": 0.0}
        values["lease_expires_at"] = None
    values.update(job_values)
    conn.execute(jobs_t.update().where(jobs_t.c.id == job_id).values(**values))
    return values["status"]


def total_stats(parts: list[dict | None]) -> dict:
    """The stats of a job or frame made of several renders: times, rays summed; the
    rate over the summed time; the device and kernel of the first."""
    parts = [p for p in parts if p]
    if not parts:
        return {}
    out = dict(parts[0])
    for key in ("render_seconds", "build_seconds", "bvh_seconds", "kernel_seconds", "rays"):
        if all(key in p for p in parts):
            out[key] = sum(p[key] for p in parts)
    out["program_built"] = any(p.get("program_built") for p in parts)
    if out.get("render_seconds"):
        out["mrays_per_s"] = out.get("rays", 0) / out["render_seconds"] / 1e6
    return out
