"""Frames as tasks in the job store: each frame claimed, leased, fenced and retried
on its own; the job aggregated from them. Part of the contract suite (``store``:
SQLite and PostgreSQL, a fake clock)."""

from __future__ import annotations

import sqlalchemy as sa
from alembic import command

from jobs.models import JobStatus
from jobs.schema import tasks as tasks_t
from jobs.store import JobStore
from tests.jobs.helpers import sha, submit, tiny_scene


def animated(start=1, end=3, step=1) -> dict:
    return tiny_scene(16, 16, frames={"start": start, "end": end, "step": step})


def test_one_task_per_frame_numbered_from_frames_start(store):
    job = submit(store, animated(2, 8, 3))
    assert [f.frame for f in store.frames(job.id)] == [2, 5, 8]
    assert {f.status for f in store.frames(job.id)} == {"queued"}
    still = submit(store, tiny_scene())
    assert [(f.frame, f.status) for f in store.frames(still.id)] == [(None, "queued")]


def test_frames_are_claimed_by_several_workers_and_fenced_apart(store, clock):
    job = submit(store, animated(1, 3))
    a, b = store.claim("a", 10), store.claim("b", 10)
    assert (a.task.frame, b.task.frame) == (1, 2)
    assert (a.attempt, b.attempt) == (1, 2)  # the job's claim counter: one token each
    assert store.heartbeat(job.id, a.attempt, progress=0.5, lease_seconds=10)
    assert store.get(job.id).progress == 0.5 / 3
    assert store.complete(job.id, b.attempt, stats={"rays": 1}, image_key=f"{job.id}-2")
    # b's token is spent: it cannot touch a's frame, nor its own again
    assert not store.heartbeat(job.id, b.attempt, progress=0.9, lease_seconds=10)
    running = store.get(job.id)
    assert running.status is JobStatus.RUNNING and running.progress == (0.5 + 1) / 3
    c = store.claim("b", 10)
    assert c.task.frame == 3
    assert store.complete(job.id, a.attempt, stats={"rays": 1}, image_key=f"{job.id}-1")
    assert store.get(job.id).status is JobStatus.RUNNING
    assert store.complete(job.id, c.attempt, stats={"rays": 1}, image_key=f"{job.id}-3")
    done = store.get(job.id)
    assert done.status is JobStatus.SUCCEEDED and done.progress == 1.0
    assert done.image_key is None and done.stats["rays"] == 3  # frames' stats summed
    frames = store.frames(job.id)
    assert [(f.frame, f.status, f.image_key) for f in frames] == [
        (n, "succeeded", f"{job.id}-{k}") for n, k in ((1, 1), (2, 2), (3, 3))
    ]
    assert store.claim("a", 10) is None


def test_a_frame_is_retried_on_its_own_then_fails_the_job(store, clock):
    job = submit(store, animated(1, 2), max_attempts=2)
    first = store.claim("a", 1)
    other = store.claim("b", 100)
    assert store.complete(job.id, other.attempt, stats={}, image_key=f"{job.id}-2")
    clock.advance(2)
    again = store.claim("c", 1)  # frame 1 taken up again; frame 2 stays done
    assert again.task.frame == 1 and again.attempt == 3
    assert store.get(job.id).status is JobStatus.RUNNING
    clock.advance(2)
    assert store.reap_expired() == 1
    failed = store.get(job.id)
    assert failed.status is JobStatus.FAILED
    assert failed.error.startswith("frame 1: the lease expired 2 time(s), max_attempts=2")
    assert [f.status for f in store.frames(job.id)] == ["failed", "succeeded"]
    assert not store.owns(job.id, first.attempt)


def test_a_failed_frame_fails_the_job_and_cancels_the_rest(store):
    job = submit(store, animated(1, 3))
    a, b = store.claim("a", 10), store.claim("b", 10)
    assert store.fail(job.id, a.attempt, error="invalid scene: boom")
    failed = store.get(job.id)
    assert failed.status is JobStatus.FAILED and failed.error == "frame 1: invalid scene: boom"
    assert [f.status for f in store.frames(job.id)] == ["failed", "cancelled", "cancelled"]
    assert not store.owns(job.id, b.attempt)
    assert store.claim("c", 10) is None
    outcomes = {c.attempt: c.outcome for c in store.claims(job.id)}
    assert outcomes == {a.attempt: "failed", b.attempt: "cancelled"}


def test_release_of_one_frame_keeps_the_job_running(store):
    job = submit(store, animated(1, 2), max_attempts=1)
    a, b = store.claim("a", 10), store.claim("b", 10)
    assert store.complete(job.id, a.attempt, stats={}, image_key=f"{job.id}-1")
    assert store.release(job.id, b.attempt)
    assert store.get(job.id).status is JobStatus.RUNNING
    again = store.claim("c", 10)
    assert again.task.frame == 2  # released, not burnt: max_attempts=1 still allows it
    # a job none of whose frames started goes back to queued when released
    other = submit(store, animated(1, 2))
    first = store.claim("d", 10)
    assert first.job.id == other.id and store.release(other.id, first.attempt)
    assert store.get(other.id).status is JobStatus.QUEUED


def test_cancel_stops_every_frame_not_yet_done(store):
    job = submit(store, animated(1, 3))
    a, b = store.claim("a", 10), store.claim("b", 10)
    assert store.complete(job.id, a.attempt, stats={}, image_key=f"{job.id}-1")
    cancelled = store.cancel(job.id)
    assert cancelled.status is JobStatus.CANCELLED
    assert [f.status for f in store.frames(job.id)] == ["succeeded", "cancelled", "cancelled"]
    assert not store.owns(job.id, b.attempt)
    assert not store.heartbeat(job.id, b.attempt, progress=0.5, lease_seconds=10)
    assert store.claim("c", 10) is None


def test_priority_and_fifo_are_the_jobs(store, clock):
    low = submit(store, animated(1, 2))
    clock.advance(1)
    high = submit(store, animated(1, 2), priority=5)
    order = [store.claim("w", 10).job.id for _ in range(4)]
    assert order == [high.id, high.id, low.id, low.id]


def test_migration_makes_one_task_per_unfinished_job(store_url):
    s = JobStore(store_url)
    s.run_alembic(command.downgrade, "0004")
    rows = []
    for i, status in enumerate(("queued", "running", "succeeded")):
        scene = tiny_scene()
        rows.append(f"{i:032x}")
        with s.engine.begin() as conn:
            conn.execute(
                sa.text(
                    "INSERT INTO jobs (id, status, priority, created_at, attempts, releases, "
                    "max_attempts, progress, scene, output_format, body_sha256, expired, "
                    "worker_id, lease_expires_at) VALUES (:id, :status, 0, :t, :a, 0, 3, 0, "
                    ":scene, 'png', :sha, false, :w, :lease)"
                ),
                {
                    "id": rows[-1], "status": status, "t": s.now(), "a": int(status != "queued"),
                    "scene": '{"version": 1}', "sha": sha(scene), "w": "old",
                    "lease": s.now() if status == "running" else None,
                },
            )  # fmt: skip
    s.migrate()
    got = s.db.all(
        sa.select(tasks_t.c.job_id, tasks_t.c.status, tasks_t.c.attempt).order_by(tasks_t.c.job_id)
    )
    assert [tuple(r) for r in got] == [(rows[0], "queued", 0), (rows[1], "running", 1)]
    # the running job's worker keeps its claim: its token still holds the task
    assert s.owns(rows[1], 1)
    s.close()


def test_retry_of_failed_frames_keeps_the_succeeded_ones(store):
    job = submit(store, animated(1, 3))
    assert (job.frames_done, job.frames_total) == (0, 3)  # the job JSON's "frames"
    a, b = store.claim("a", 10), store.claim("b", 10)
    assert store.complete(job.id, a.attempt, stats={"rays": 1}, image_key=f"{job.id}-1")
    assert store.get(job.id).frames_done == 1
    assert store.fail(job.id, b.attempt, error="render failed: boom")
    assert [f.status for f in store.frames(job.id)] == ["succeeded", "failed", "cancelled"]
    retried = store.retry(job.id, frames_only=True)
    assert retried.status is JobStatus.QUEUED and retried.error is None
    assert retried.frames_done == 1  # frame 1 kept its image
    frames = store.frames(job.id)
    assert [(f.status, f.image_key) for f in frames] == [
        ("succeeded", f"{job.id}-1"), ("queued", None), ("queued", None)
    ]  # fmt: skip
    c, d = store.claim("c", 10), store.claim("d", 10)
    assert (c.task.frame, d.task.frame) == (2, 3)  # frame 1 is not rendered again
    assert store.claim("e", 10) is None
    assert store.complete(job.id, c.attempt, stats={"rays": 1}, image_key=f"{job.id}-x")
    assert store.complete(job.id, d.attempt, stats={"rays": 1}, image_key=f"{job.id}-y")
    done = store.get(job.id)
    assert done.status is JobStatus.SUCCEEDED and done.stats["rays"] == 3
    assert (done.frames_done, done.frames_total) == (3, 3)


def test_a_whole_retry_renders_every_frame_again(store):
    job = submit(store, animated(1, 2))
    a, b = store.claim("a", 10), store.claim("b", 10)
    assert store.complete(job.id, a.attempt, stats={}, image_key=f"{job.id}-1")
    assert store.fail(job.id, b.attempt, error="render failed: boom")
    assert store.retry(job.id).frames_done == 0
    assert [(f.status, f.image_key) for f in store.frames(job.id)] == [("queued", None)] * 2
    assert [store.claim("c", 10).task.frame, store.claim("d", 10).task.frame] == [1, 2]
