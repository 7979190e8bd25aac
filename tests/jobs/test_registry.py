"""The worker registry (:mod:`jobs.registry`), part of the storage contract: every
backend passes these (see ``BACKENDS`` in conftest)."""

from __future__ import annotations

from tests.jobs.helpers import submit


def test_workers_register_claim_heartbeat_and_finish(store, clock):
    store.register_worker("w1", lease_seconds=3, device="pthread-cpu", host="render-1", pid=42)
    (w,) = store.workers()
    assert (w.id, w.host, w.pid, w.device, w.state) == (
        "w1",
        "render-1",
        42,
        "pthread-cpu",
        "active",
    )
    assert w.current_job is None and w.jobs_done == 0 and w.started_at == clock()

    a, b = submit(store), submit(store)
    clock.advance(1)
    claim = store.claim("w1", 3)
    (w,) = store.workers()
    assert w.current_job == a.id and w.last_heartbeat == clock()
    clock.advance(2)
    assert store.heartbeat(a.id, claim.attempt, progress=0.5, lease_seconds=3)
    assert store.workers()[0].last_heartbeat == clock()
    store.complete(a.id, claim.attempt, stats={}, image_key="k")
    (w,) = store.workers()
    assert w.current_job is None and w.jobs_done == 1
    claim = store.claim("w1", 3)
    store.fail(b.id, claim.attempt, error="x")
    assert store.workers()[0].jobs_done == 1  # done means rendered to success
    assert (w.host, w.pid, w.device, w.state) == ("render-1", 42, "pthread-cpu", "active")
    assert (w.last_heartbeat - w.started_at).total_seconds() == 3


def test_a_silent_worker_is_lost_and_its_job_taken_up(store, clock):
    store.register_worker("dead", lease_seconds=2, host="h", pid=1)
    store.register_worker("alive", lease_seconds=2, host="h", pid=2)
    job = submit(store)
    store.claim("dead", 2)
    clock.advance(1.5)
    assert store.worker_heartbeat("alive", lease_seconds=2)
    clock.advance(1)  # "dead" is silent past its lease; "alive" is not
    states = {w.id: (w.state, w.current_job) for w in store.workers()}
    assert states == {"dead": ("lost", None), "alive": ("active", None)}  # before any reap
    claim = store.claim("alive", 2)  # reaps: the job is taken up, the worker marked lost
    assert claim.job.id == job.id and claim.attempt == 2
    assert {w.id: w.state for w in store.workers()} == {"dead": "lost", "alive": "active"}
    assert [w.id for w in store.workers(state="lost")] == ["dead"]
    # A lost worker that speaks again is active again (it was only slow).
    assert store.worker_heartbeat("dead", lease_seconds=2)
    assert store.workers(state="lost") == []


def test_stopped_workers_and_forgetting_them(store, clock):
    store.register_worker("a", lease_seconds=5, host="h", pid=1)
    store.register_worker("b", lease_seconds=5, host="h", pid=2)
    store.worker_stopped("a")
    assert {w.id: w.state for w in store.workers()} == {"a": "stopped", "b": "active"}
    assert not store.worker_heartbeat("a", lease_seconds=5)  # stopped stays stopped
    clock.advance(100)
    assert store.forget_workers(older_than_seconds=50) == 1  # "a" (stopped)
    assert {w.id: w.state for w in store.workers()} == {"b": "lost"}
    assert store.forget_workers(older_than_seconds=50) == 0  # "b" shows lost, not yet marked
    store.reap_expired()
    assert store.forget_workers(older_than_seconds=50) == 1
    assert store.workers() == []
    store.register_worker("a", lease_seconds=5, host="h2", pid=3)  # a restart re-registers
    assert [(w.id, w.host, w.state) for w in store.workers()] == [("a", "h2", "active")]
