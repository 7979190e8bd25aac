"""The events table and the webhook outbox, on SQLite and PostgreSQL (the ``store``
fixture): each state change of a job is one event, in id order, written with the
change; a finished job with a notify_url owes one delivery."""

from __future__ import annotations

import asyncio
import threading

import pytest

from jobs import events, outbox
from jobs.store import JobStore
from tests.jobs.helpers import submit


def kinds_and_statuses(store, job_id):
    return [(e.kind, e.data.get("status")) for e in events.read_after(store.db, 0, job_id=job_id)]


def test_each_transition_is_one_status_event_in_order(store):
    job = submit(store)
    claim = store.claim("w1", lease_seconds=30)
    assert store.heartbeat(job.id, claim.attempt, progress=0.5, lease_seconds=30)
    assert store.complete(job.id, claim.attempt, stats={}, image_key="k")
    other = submit(store)
    store.cancel(other.id)
    assert kinds_and_statuses(store, job.id) == [
        ("status", "queued"),
        ("status", "running"),
        ("progress", "running"),
        ("status", "succeeded"),
    ]
    assert kinds_and_statuses(store, other.id) == [("status", "queued"), ("status", "cancelled")]
    all_events = events.read_after(store.db, 0)
    ids = [e.id for e in all_events]
    assert ids == sorted(ids) and len(set(ids)) == 6
    last = all_events[-1]
    assert last.data["id"] == other.id and last.data["finished_at"] is not None
    assert events.last_id(store.db) == last.id
    # Resuming after any id gives exactly the rest.
    for i, e in enumerate(all_events):
        assert [x.id for x in events.read_after(store.db, e.id)] == ids[i + 1 :]


def test_release_defer_and_expiry_are_status_events(store, clock):
    job = submit(store)
    c1 = store.claim("w1", lease_seconds=30)
    assert store.release(job.id, c1.attempt)
    c2 = store.claim("w1", lease_seconds=30)
    assert store.defer(job.id, c2.attempt, error="disk full") is not None
    clock.advance(3600)
    store.claim("w1", lease_seconds=5)
    clock.advance(10)
    assert store.reap_expired() == 1
    statuses = [s for _, s in kinds_and_statuses(store, job.id)]
    assert statuses == ["queued", "running", "queued", "running", "queued", "running", "queued"]


def test_progress_events_are_rate_limited(store):
    job = submit(store)
    claim = store.claim("w1", lease_seconds=30)
    for i in range(10):
        assert store.heartbeat(job.id, claim.attempt, progress=i / 10, lease_seconds=30)
    progress = [e for e in events.read_after(store.db, 0, job_id=job.id) if e.kind == "progress"]
    # ten writes well within PROGRESS_SECONDS: one event
    assert [e.data["progress"] for e in progress] == [0.0]


def test_emit_refuses_an_unknown_kind(store):
    job = submit(store)
    with store.db.write() as conn, pytest.raises(ValueError, match="frame"):
        events.emit(conn, job.id, "nonsense", {})
    with store.db.write() as conn:
        events.emit(conn, job.id, "frame", {"frame": 3})
    assert events.read_after(store.db, 0, job_id=job.id)[-1].data == {"frame": 3, "id": job.id}


def test_a_finished_job_with_a_notify_url_owes_one_delivery(store):
    job = submit(store, notify_url="https://example.org/hook")
    plain = submit(store)
    claim = store.claim("w1", lease_seconds=30)
    assert outbox.deliveries(store.db) == []  # not before it finishes
    assert store.fail(job.id, claim.attempt, error="boom")
    store.cancel(plain.id)
    [d] = outbox.deliveries(store.db)
    assert d.job_id == job.id and d.url == "https://example.org/hook"
    assert d.id.startswith("msg_") and len(d.id) == 36 and d.attempts == 0
    assert '"type":"job.failed"' in d.body and '"error":"boom"' in d.body
    [due] = outbox.claim_due(store.db, hold_seconds=60)
    assert (due.id, due.attempts) == (d.id, 1)
    assert outbox.claim_due(store.db, hold_seconds=60) == []  # held by the attempt
    outbox.retry_at(store.db, d.id, 0.0, "HTTP 500")
    [again] = outbox.claim_due(store.db, hold_seconds=60)
    assert again.attempts == 2
    outbox.delivered(store.db, d.id)
    [done] = outbox.deliveries(store.db)
    assert done.delivered_at is not None and done.last_error is None
    assert outbox.claim_due(store.db, hold_seconds=0) == []
    # An ended delivery goes with the events' retention, not before.
    events.prune(store.db, 3600)
    assert [x.id for x in outbox.deliveries(store.db)] == [d.id]
    pending = submit(store, notify_url="https://example.org/other")
    store.cancel(pending.id)
    events.prune(store.db, 0)
    assert [x.job_id for x in outbox.deliveries(store.db)] == [pending.id]  # not ended yet


def test_prune_drops_old_events(store_url):
    with JobStore(store_url) as s:
        job = submit(s)
        assert events.prune(s.db, 3600) == 0
        assert events.prune(s.db, 0) == 1
        assert events.read_after(s.db, 0, job_id=job.id) == []


def test_hub_wakes_a_subscriber_on_a_commit_elsewhere(store_url):
    """Another store (another process's) commits an event: the hub wakes at once."""
    if store_url.endswith(":memory:"):
        pytest.skip("an in-memory database has no wake-ups")
    with JobStore(store_url) as s, JobStore(store_url) as writer:
        hub = events.EventHub(s.db)
        hub.start()

        async def wait_for_event() -> float:
            loop = asyncio.get_running_loop()
            with hub.subscribe() as woken:
                await asyncio.sleep(0.3)  # the listener is up
                t0 = loop.time()
                threading.Thread(target=lambda: submit(writer)).start()
                await asyncio.wait_for(woken.wait(), timeout=5)
                return loop.time() - t0

        try:
            assert asyncio.run(wait_for_event()) < 2.0
        finally:
            hub.close()
