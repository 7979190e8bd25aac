"""The storage contract: every backend passes these (see ``BACKENDS`` in conftest)."""

from __future__ import annotations

import time
from datetime import UTC

import pytest

from jobs.models import (
    IdempotencyConflict,
    InvalidCursor,
    InvalidTransition,
    JobNotFound,
    JobStatus,
)
from jobs.store import JobStore
from tests.jobs.helpers import sha, submit, tiny_scene

LEASE = 10.0


# -- submit, get --------------------------------------------------------------


def test_submit_then_get_round_trips(store):
    scene = tiny_scene(width=20)
    job, created = store.submit(
        scene, output_format="exr", priority=5, body_sha256=sha(scene), max_attempts=2
    )
    assert created
    assert len(job.id) == 32 and int(job.id, 16) >= 0
    assert job.status is JobStatus.QUEUED and job.status == "queued"
    assert (job.priority, job.attempts, job.max_attempts, job.progress) == (5, 0, 2, 0.0)
    assert job.scene == scene and job.output_format == "exr"
    assert job.created_at.tzinfo is not None and job.created_at.utcoffset().total_seconds() == 0
    assert job.started_at is job.finished_at is job.worker_id is job.image_key is None
    assert not job.expired
    assert store.get(job.id) == job


def test_get_unknown_raises(store):
    with pytest.raises(JobNotFound):
        store.get("0" * 32)


def test_times_are_stored_as_utc(store_url):
    """The system clock path (no fake clock) gives aware UTC datetimes."""
    with JobStore(store_url) as s:
        job = submit(s)
        assert job.created_at.tzinfo is UTC


def test_idempotency_same_key_same_body_returns_the_job(store):
    scene = tiny_scene()
    first, created = store.submit(
        scene, output_format="png", idempotency_key="abc", body_sha256=sha(scene)
    )
    again, created_again = store.submit(
        scene, output_format="png", idempotency_key="abc", body_sha256=sha(scene)
    )
    assert created and not created_again
    assert again == first
    assert store.counts()["queued"] == 1


def test_idempotency_same_key_other_body_conflicts(store):
    a, b = tiny_scene(width=8), tiny_scene(width=9)
    store.submit(a, output_format="png", idempotency_key="abc", body_sha256=sha(a))
    with pytest.raises(IdempotencyConflict):
        store.submit(b, output_format="png", idempotency_key="abc", body_sha256=sha(b))
    # Other keys (and no key) are independent.
    _, created = store.submit(b, output_format="png", idempotency_key="xyz", body_sha256=sha(b))
    assert created
    assert store.counts()["queued"] == 2


def test_submit_refuses_max_attempts_below_one(store):
    with pytest.raises(ValueError):
        submit(store, max_attempts=0)


# -- list -------------------------------------------------------------------------


def test_list_newest_first_with_cursor(store, clock):
    ids = []
    for _ in range(7):
        ids.append(submit(store).id)
        clock.advance(1)
    seen, cursor, pages = [], None, 0
    while True:
        page, cursor = store.list(limit=3, cursor=cursor)
        pages += 1
        seen += [j.id for j in page]
        if cursor is None:
            break
        assert isinstance(cursor, str)
    assert seen == ids[::-1]
    assert pages == 3


def test_list_exact_page_has_no_next(store):
    for _ in range(3):
        submit(store)
    page, cursor = store.list(limit=3)
    assert len(page) == 3 and cursor is None


def test_list_status_filter(store):
    a, b, c = submit(store), submit(store), submit(store)
    store.cancel(b.id)
    claim = store.claim("w", LEASE)
    assert claim.job.id == a.id
    queued, _ = store.list(status=JobStatus.QUEUED)
    assert [j.id for j in queued] == [c.id]
    running, _ = store.list(status=JobStatus.RUNNING)
    assert [j.id for j in running] == [a.id]
    cancelled, _ = store.list(status="cancelled")
    assert [j.id for j in cancelled] == [b.id]
    assert store.list(status=JobStatus.FAILED) == ([], None)


def test_list_filter_and_cursor_together(store):
    jobs = [submit(store) for _ in range(6)]
    for j in jobs[::2]:
        store.cancel(j.id)
    page, cursor = store.list(status=JobStatus.QUEUED, limit=2)
    rest, end = store.list(status=JobStatus.QUEUED, limit=2, cursor=cursor)
    assert [j.id for j in page + rest] == [jobs[5].id, jobs[3].id, jobs[1].id]
    assert end is None


@pytest.mark.parametrize("cursor", ["", "nonsense", "ajE6", "!!!!", "eDoxMg"])
def test_list_bad_cursor(store, cursor):
    with pytest.raises(InvalidCursor):
        store.list(cursor=cursor)
    assert issubclass(InvalidCursor, ValueError)


def test_list_without_scenes(store):
    submit(store)
    (job,), _ = store.list(include_scene=False)
    assert job.scene == {}


# -- cancel -----------------------------------------------------------------------


def test_cancel_queued_job_is_never_claimed(store):
    job = submit(store)
    cancelled = store.cancel(job.id)
    assert cancelled.status is JobStatus.CANCELLED and cancelled.finished_at is not None
    assert store.claim("w", LEASE) is None
    assert store.claims(job.id) == []


def test_cancel_running_job_stops_its_worker(store):
    job = submit(store)
    claim = store.claim("w", LEASE)
    assert store.cancel(job.id).status is JobStatus.CANCELLED
    assert not store.owns(job.id, claim.attempt)
    assert not store.heartbeat(job.id, claim.attempt, progress=0.5, lease_seconds=LEASE)
    assert not store.complete(job.id, claim.attempt, stats={}, image_key="k")
    assert not store.fail(job.id, claim.attempt, error="x")
    assert not store.release(job.id, claim.attempt)
    final = store.get(job.id)
    assert final.status is JobStatus.CANCELLED and final.image_key is None
    assert [c.outcome for c in store.claims(job.id)] == ["cancelled"]


@pytest.mark.parametrize("end", ["complete", "fail", "cancel"])
def test_cancel_finished_job_is_an_invalid_transition(store, end):
    job = submit(store)
    claim = store.claim("w", LEASE)
    if end == "complete":
        store.complete(job.id, claim.attempt, stats={}, image_key="k")
    elif end == "fail":
        store.fail(job.id, claim.attempt, error="boom")
    else:
        store.cancel(job.id)
    before = store.get(job.id)
    with pytest.raises(InvalidTransition):
        store.cancel(job.id)
    assert store.get(job.id) == before


def test_cancel_unknown_raises(store):
    with pytest.raises(JobNotFound):
        store.cancel("f" * 32)


# -- claim --------------------------------------------------------------------------


def test_claim_empty_queue(store):
    assert store.claim("w", LEASE) is None


def test_claim_order_priority_then_age(store, clock):
    old_low = submit(store, priority=0)
    clock.advance(1)
    high = submit(store, priority=10)
    clock.advance(1)
    new_low = submit(store, priority=0)
    clock.advance(1)
    negative = submit(store, priority=-5)
    clock.advance(1)
    newer_high = submit(store, priority=10)
    order = [store.claim("w", LEASE).job.id for _ in range(5)]
    assert order == [high.id, newer_high.id, old_low.id, new_low.id, negative.id]
    assert store.claim("w", LEASE) is None


def test_claim_same_instant_is_insertion_order(store):
    """The fake clock does not move: ties on created_at fall back to insertion."""
    ids = [submit(store).id for _ in range(5)]
    assert [store.claim("w", LEASE).job.id for _ in range(5)] == ids


def test_claim_marks_running(store, clock):
    job = submit(store)
    claim = store.claim("worker-1", LEASE)
    assert claim.attempt == 1
    assert claim.job.id == job.id and claim.job.status is JobStatus.RUNNING
    assert claim.job.worker_id == "worker-1" and claim.job.attempts == 1
    assert claim.job.started_at == clock()
    assert store.get(job.id) == claim.job
    assert store.owns(job.id, 1)
    assert store.queue_depth() == 0


# -- leases ---------------------------------------------------------------------------


def test_heartbeat_records_progress_and_extends_lease(store, clock):
    job = submit(store)
    claim = store.claim("w", 2)
    for step in range(1, 5):
        clock.advance(1.5)  # past the first lease, but each heartbeat renews it
        assert store.heartbeat(job.id, claim.attempt, progress=step / 4, lease_seconds=2)
        assert store.claim("other", 2) is None
    assert store.get(job.id).progress == 1.0
    assert store.reap_expired() == 0


def test_heartbeat_clamps_progress(store):
    submit(store)
    claim = store.claim("w", LEASE)
    store.heartbeat(claim.job.id, claim.attempt, progress=7, lease_seconds=LEASE)
    assert store.get(claim.job.id).progress == 1.0
    store.heartbeat(claim.job.id, claim.attempt, progress=-1, lease_seconds=LEASE)
    assert store.get(claim.job.id).progress == 0.0


def test_expired_lease_is_taken_up_by_the_next_claim(store, clock):
    job = submit(store)
    first = store.claim("dead", 2)
    store.heartbeat(job.id, first.attempt, progress=0.4, lease_seconds=2)
    clock.advance(1.9)
    assert store.claim("other", 2) is None  # still leased
    clock.advance(0.2)
    second = store.claim("other", 2)
    assert second is not None and second.job.id == job.id
    assert second.attempt == 2 and second.job.worker_id == "other"
    assert second.job.progress == 0.0
    assert [(c.worker_id, c.attempt, c.outcome) for c in store.claims(job.id)] == [
        ("dead", 1, "expired"),
        ("other", 2, None),
    ]


def test_expired_lease_with_the_real_clock(store_url):
    """The same with the system clock and a short real lease."""
    with JobStore(store_url) as s:
        job = submit(s)
        s.claim("dead", 0.3)
        assert s.claim("other", 5) is None
        time.sleep(0.4)
        claim = s.claim("other", 5)
        assert claim.job.id == job.id and claim.attempt == 2


def test_stale_attempt_writes_are_refused(store, clock):
    job = submit(store)
    stale = store.claim("dead", 1)
    clock.advance(2)
    fresh = store.claim("alive", 10)
    assert fresh.attempt == stale.attempt + 1
    assert not store.owns(job.id, stale.attempt)
    assert not store.heartbeat(job.id, stale.attempt, progress=0.9, lease_seconds=10)
    assert not store.complete(job.id, stale.attempt, stats={"stale": True}, image_key="stale")
    assert not store.fail(job.id, stale.attempt, error="stale")
    assert not store.release(job.id, stale.attempt)
    now = store.get(job.id)
    assert now.status is JobStatus.RUNNING and now.worker_id == "alive" and now.progress == 0
    assert store.complete(job.id, fresh.attempt, stats={"ok": True}, image_key="fresh")
    # ...and after the fresh attempt finished, the stale one still cannot touch it.
    assert not store.complete(job.id, stale.attempt, stats={"stale": True}, image_key="stale")
    done = store.get(job.id)
    assert done.status is JobStatus.SUCCEEDED
    assert (done.stats, done.image_key) == ({"ok": True}, "fresh")


def test_late_heartbeat_before_anyone_takes_the_job_up_keeps_it(store, clock):
    """An expired lease is lost when a claim or reap takes the job up, not before."""
    job = submit(store)
    claim = store.claim("slow", 1)
    clock.advance(5)
    assert store.heartbeat(job.id, claim.attempt, progress=0.5, lease_seconds=10)
    assert store.reap_expired() == 0
    assert store.complete(job.id, claim.attempt, stats={}, image_key="k")


def test_max_attempts_then_failed_with_reason(store, clock):
    job = submit(store, max_attempts=3)
    for attempt in (1, 2, 3):
        claim = store.claim(f"w{attempt}", 1)
        assert claim.attempt == attempt
        clock.advance(2)
    assert store.claim("w4", 1) is None  # the third expiry failed it instead
    failed = store.get(job.id)
    assert failed.status is JobStatus.FAILED and failed.attempts == 3
    assert "lease expired 3 time(s)" in failed.error and "w3" in failed.error
    assert failed.finished_at == clock()
    assert [c.outcome for c in store.claims(job.id)] == ["expired"] * 3


def test_reap_expired(store, clock):
    a = submit(store, max_attempts=1)
    b = submit(store, max_attempts=2)
    c = submit(store)
    store.claim("w", 1)
    store.claim("w", 1)
    store.claim("w", 100)
    clock.advance(2)
    assert store.reap_expired() == 2
    assert store.get(a.id).status is JobStatus.FAILED
    assert store.get(b.id).status is JobStatus.QUEUED
    assert store.get(b.id).worker_id is None and store.get(b.id).started_at is None
    assert store.get(c.id).status is JobStatus.RUNNING
    assert store.reap_expired() == 0


def test_release_hands_the_job_back_without_burning_an_attempt(store, clock):
    job = submit(store, max_attempts=1)
    first = store.claim("stopping", LEASE)
    store.heartbeat(job.id, first.attempt, progress=0.5, lease_seconds=LEASE)
    assert store.release(job.id, first.attempt)
    back = store.get(job.id)
    assert back.status is JobStatus.QUEUED and back.progress == 0 and back.worker_id is None
    assert not store.release(job.id, first.attempt)  # once
    # The next claim gets a new fencing token; the released one is dead.
    second = store.claim("next", 1)
    assert second.attempt == 2
    assert not store.heartbeat(job.id, first.attempt, progress=1, lease_seconds=LEASE)
    # max_attempts=1 and one claim was released: one expiry is still allowed...
    clock.advance(2)
    third = store.claim("again", 1)
    assert third is None  # ...and it was the last: failed
    assert store.get(job.id).status is JobStatus.FAILED
    assert [c.outcome for c in store.claims(job.id)] == ["released", "expired"]


def test_fail_records_the_reason(store):
    job = submit(store)
    claim = store.claim("w", LEASE)
    assert store.fail(job.id, claim.attempt, error="RenderError: kernel build failed")
    failed = store.get(job.id)
    assert failed.status is JobStatus.FAILED
    assert failed.error == "RenderError: kernel build failed"
    assert store.claim("w", LEASE) is None  # a failed render is not retried
    assert not store.complete(job.id, claim.attempt, stats={}, image_key="k")


# -- images, counts, claims log --------------------------------------------------------


def test_expire_images(store, clock):
    done = []
    for _ in range(3):
        job = submit(store)
        claim = store.claim("w", LEASE)
        store.complete(job.id, claim.attempt, stats={}, image_key=f"key-{job.id}")
        done.append(job)
        clock.advance(10)
    failed = submit(store)
    store.fail(failed.id, store.claim("w", LEASE).attempt, error="x")
    assert store.expire_images(older_than_seconds=25) == [f"key-{done[0].id}"]
    assert store.get(done[0].id).expired and not store.get(done[1].id).expired
    assert store.expire_images(older_than_seconds=15) == [f"key-{done[1].id}"]
    assert store.expire_images(older_than_seconds=0) == [f"key-{done[2].id}"]
    assert store.expire_images(older_than_seconds=0) == []  # each key is returned once
    assert not store.get(failed.id).expired
    assert store.get(done[0].id).status is JobStatus.SUCCEEDED  # still succeeded


def test_counts_and_queue_depth(store):
    assert store.counts() == {s.value: 0 for s in JobStatus}
    assert store.queue_depth() == 0
    jobs = [submit(store) for _ in range(6)]
    store.cancel(jobs[5].id)
    c1 = store.claim("w", LEASE)
    c2 = store.claim("w", LEASE)
    store.claim("w", LEASE)
    store.complete(c1.job.id, c1.attempt, stats={}, image_key="k")
    store.fail(c2.job.id, c2.attempt, error="x")
    assert store.counts() == {
        "queued": 2,
        "running": 1,
        "succeeded": 1,
        "failed": 1,
        "cancelled": 1,
    }
    assert store.queue_depth() == 2


def test_claims_log_counts_every_claim(store, clock):
    a, b = submit(store), submit(store)
    ca = store.claim("w1", 1)
    cb = store.claim("w2", LEASE)
    store.complete(b.id, cb.attempt, stats={}, image_key="k")
    clock.advance(2)
    ca2 = store.claim("w3", LEASE)
    store.release(a.id, ca2.attempt)
    log = store.claims()
    assert [(r.job_id, r.attempt, r.worker_id, r.outcome) for r in log] == [
        (a.id, 1, "w1", "expired"),
        (b.id, 1, "w2", "succeeded"),
        (a.id, 2, "w3", "released"),
    ]
    assert all(r.claimed_at.tzinfo is not None and r.ended_at for r in log)
    assert [r.attempt for r in store.claims(a.id)] == [ca.attempt, ca2.attempt]
