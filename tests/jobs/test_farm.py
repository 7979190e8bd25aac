"""Farm controls in the store, on every backend: priority changes and retries in every
state, tag routing at claim time, names, labels and list filters, and why a job waits."""

from __future__ import annotations

import numpy as np
import pytest

from jobs import routing
from jobs.models import InvalidTransition, JobNotFound, JobStatus, NoFrames
from jobs.worker import Worker
from kernels.image import read_image
from kernels.reference import render_reference
from kernels.scene import parse_scene
from tests.jobs.helpers import submit, tiny_scene

LEASE = 10.0
UNKNOWN = "0" * 32


def _in_state(store, state: str):
    """A job brought to ``state`` the way the queue does it (claims, fail, cancel)."""
    job = submit(store)
    if state == "queued":
        return job
    claim = store.claim("w", LEASE)
    assert claim.job.id == job.id
    if state == "succeeded":
        assert store.complete(job.id, claim.attempt, stats={}, image_key=None)
    elif state == "failed":
        assert store.fail(job.id, claim.attempt, error="render failed: boom")
    elif state == "cancelled":
        store.cancel(job.id)
    return store.get(job.id)


# -- PATCH priority -------------------------------------------------------------


@pytest.mark.parametrize("state", ["queued", "running"])
def test_set_priority_changes_a_queued_or_running_job(store, state):
    job = _in_state(store, state)
    changed = store.set_priority(job.id, 7)
    assert changed.priority == 7 and changed.status == state
    assert store.set_priority(job.id, 7) == changed  # idempotent
    assert store.get(job.id).priority == 7


@pytest.mark.parametrize("state", ["succeeded", "failed", "cancelled"])
def test_set_priority_refuses_a_finished_job(store, state):
    job = _in_state(store, state)
    with pytest.raises(InvalidTransition, match=f"is {state}"):
        store.set_priority(job.id, 7)
    assert store.get(job.id).priority == 0


def test_set_priority_of_an_unknown_job(store):
    with pytest.raises(JobNotFound):
        store.set_priority(UNKNOWN, 1)


def test_a_raised_priority_is_claimed_first(store):
    older, newer = submit(store), submit(store)
    store.set_priority(newer.id, 5)
    assert store.claim("w", LEASE).job.id == newer.id
    assert store.claim("w", LEASE).job.id == older.id


# -- retry ----------------------------------------------------------------------


@pytest.mark.parametrize("state", ["failed", "cancelled"])
def test_retry_requeues_a_failed_or_cancelled_job(store, clock, state):
    job = _in_state(store, state)
    retried = store.retry(job.id, max_attempts=3)
    assert retried.status is JobStatus.QUEUED
    assert retried.error is retried.finished_at is retried.started_at is None
    assert retried.worker_id is retried.stats is retried.image_key is None
    assert retried.progress == 0.0
    assert retried.attempts == job.attempts == 1  # the fencing token goes on counting
    assert retried.max_attempts == 3  # each task queued again has a fresh budget (claims reset)
    assert (retried.scene, retried.created_at) == (job.scene, job.created_at)
    claim = store.claim("w2", LEASE)
    assert (claim.job.id, claim.attempt) == (job.id, 2)
    assert not store.complete(job.id, 1, stats={}, image_key=None)  # the old attempt: fenced
    assert store.complete(job.id, 2, stats={"rays": 1}, image_key=None)
    assert [(c.attempt, c.outcome) for c in store.claims(job.id)] == [
        (1, state),
        (2, "succeeded"),
    ]


@pytest.mark.parametrize("state", ["queued", "running", "succeeded"])
def test_retry_refuses_other_states(store, state):
    job = _in_state(store, state)
    with pytest.raises(InvalidTransition, match=f"is {state}"):
        store.retry(job.id)
    assert store.get(job.id).status == state


def test_retry_of_failed_frames_when_the_job_has_none(store):
    job = _in_state(store, "failed")
    with pytest.raises(NoFrames, match="has no frames"):
        store.retry(job.id, frames_only=True)
    assert store.get(job.id).status is JobStatus.FAILED  # nothing changed
    with pytest.raises(InvalidTransition, match="is queued"):  # the state is checked first
        store.retry(submit(store).id, frames_only=True)


def test_retry_of_an_unknown_job(store):
    with pytest.raises(JobNotFound):
        store.retry(UNKNOWN)


def test_retry_gives_a_new_budget_of_lost_claims(store, clock):
    job = submit(store, max_attempts=1)
    store.claim("w", LEASE)
    clock.advance(LEASE + 1)
    store.reap_expired()
    assert store.get(job.id).status is JobStatus.FAILED  # one lost claim used it up
    store.retry(job.id, max_attempts=2)
    for expected in (JobStatus.QUEUED, JobStatus.FAILED):  # two more lost claims
        assert store.claim("w", LEASE).job.id == job.id
        clock.advance(LEASE + 1)
        store.reap_expired()
        assert store.get(job.id).status is expected
    assert "expired 2 time(s), max_attempts=2" in store.get(job.id).error  # since the retry


# -- tags ---------------------------------------------------------------------


def test_claims_follow_the_workers_tags(store):
    plain = submit(store)
    fp64 = submit(store, requires=("fp64",))
    both = submit(store, requires=("fp64", "big"), priority=9)
    assert store.get(both.id).requires == ("big", "fp64")
    assert store.claim("none", LEASE).job.id == plain.id
    assert store.claim("none", LEASE) is None  # the rest need tags it lacks
    assert store.claim("fp", LEASE, tags=("fp64",)).job.id == fp64.id
    assert store.claim("fp", LEASE, tags=("fp64", "gpu")) is None  # big is missing
    assert store.claim("all", LEASE, tags=("big", "fp64", "x")).job.id == both.id


def test_a_tagged_worker_takes_untagged_jobs_by_priority(store):
    low = submit(store, requires=("big",))
    high = submit(store, priority=5)
    assert store.claim("w", LEASE, tags=("big",)).job.id == high.id
    assert store.claim("w", LEASE, tags=("big",)).job.id == low.id


def test_a_tag_that_contains_another_does_not_match_it(store):
    """ ",fp64," is not inside ",fp64x,": tags match whole, not as substrings."""
    submit(store, requires=("fp64x",))
    submit(store, requires=("fp6",))
    assert store.claim("w", LEASE, tags=("fp64",)) is None
    assert store.claim("w", LEASE, tags=("fp64x", "fp6")) is not None


def test_tags_and_labels_are_checked():
    assert routing.parse_tags(" fp64,big , fp64") == ("big", "fp64")
    assert routing.parse_tags(["a", "b,c"]) == ("a", "b", "c")
    for bad, why in (("FP64", "is not a tag"), ("a b", "is not a tag"), ("x" * 33, "not a tag")):
        with pytest.raises(ValueError, match=why):
            routing.parse_tags(bad, what="requires")
    with pytest.raises(ValueError, match="at most 16"):
        routing.parse_tags([f"t{i}" for i in range(17)])
    assert routing.parse_labels(["shot=sq010", "dept=light,v=", "shot=sq020"]) == {
        "shot": "sq020",
        "dept": "light",
        "v": "",
    }
    for bad in ("shot", "Shot=1", "=1", "k=a b", "k=" + "x" * 65):
        with pytest.raises(ValueError, match="labels"):
            routing.parse_labels(bad)
    with pytest.raises(ValueError, match="at most 200"):
        routing.check_name("n" * 201)
    with pytest.raises(ValueError, match="control characters"):
        routing.check_name("a\nb")


def test_the_device_tag():
    class Device:
        extensions = "cl_khr_fp64 cl_khr_int64_base_atomics"

    assert routing.device_tags(Device()) == ("fp64",)
    Device.extensions = "cl_khr_int64_base_atomics"
    assert routing.device_tags(Device()) == ()
    assert routing.device_tags(None) == ()


# -- waiting -------------------------------------------------------------------


def test_live_tags_and_waiting_reasons(store, clock):
    assert store.live_tags() == []
    assert "no live worker on this server" in routing.waiting_reason((), store.live_tags())
    store.register_worker("a", lease_seconds=LEASE, tags=("fp64",))
    store.register_worker("b", lease_seconds=3 * LEASE, tags=("big",))
    assert sorted(store.live_tags()) == [("big",), ("fp64",)]
    assert {w.id: w.tags for w in store.workers()} == {"a": ("fp64",), "b": ("big",)}
    assert routing.waiting_reason((), store.live_tags()) is None
    assert routing.waiting_reason(("fp64",), store.live_tags()) is None
    reason = routing.waiting_reason(("big", "fp64"), store.live_tags())
    assert "no live worker carries tag(s) big" in reason or "tag(s) fp64" in reason
    assert "--tags big,fp64" in reason
    clock.advance(LEASE + 1)  # a is silent past its lease: not live
    assert store.live_tags() == [("big",)]
    assert "tag(s) fp64" in routing.waiting_reason(("fp64",), store.live_tags())
    store.worker_stopped("b")
    assert store.live_tags() == []


# -- names, labels, list filters ---------------------------------------------------


def test_name_and_labels_round_trip_and_filter_the_list(store, clock):
    a = submit(store, name="hero shot", labels={"shot": "sq010", "dept": "light"})
    clock.advance(10)
    b = submit(store, labels={"shot": "sq010"})
    clock.advance(10)
    c = submit(store, labels={"shot": "sq020"})
    got = store.get(a.id)
    assert (got.name, got.labels, got.requires) == (
        "hero shot",
        {"shot": "sq010", "dept": "light"},
        (),
    )
    assert store.get(c.id).name is None

    def ids(**kw):
        return [j.id for j in store.list(include_scene=False, **kw)[0]]

    assert ids(labels={"shot": "sq010"}) == [b.id, a.id]
    assert ids(labels={"shot": "sq010", "dept": "light"}) == [a.id]
    assert ids(labels={"shot": "sq030"}) == []
    assert ids(created_after=a.created_at) == [c.id, b.id]
    assert ids(created_before=c.created_at) == [b.id, a.id]
    assert ids(created_after=a.created_at, created_before=c.created_at) == [b.id]
    store.cancel(b.id)
    assert ids(labels={"shot": "sq010"}, status=JobStatus.QUEUED) == [a.id]
    # the cursor pages through the filtered list
    page, cursor = store.list(labels={"shot": "sq010"}, limit=1)
    assert [j.id for j in page] == [b.id] and cursor
    page, cursor = store.list(labels={"shot": "sq010"}, limit=1, cursor=cursor)
    assert [j.id for j in page] == [a.id] and cursor is None


# -- a real worker ------------------------------------------------------------------


def test_a_tagged_worker_renders_only_what_it_may(store, images, renderer):
    """A real PoCL render through a Worker with tags: it skips the job needing a tag it
    lacks and renders the fp64 one (its device gives it the fp64 tag), every pixel
    within 1e-6 of the float64 reference (the fp64 kernel's tolerance, test_render)."""
    if "cl_khr_fp64" not in renderer.device.extensions:
        pytest.skip("the OpenCL device has no fp64")
    scene = tiny_scene(width=24, height=18, render={"precision": "fp64"})
    gpu = submit(store, scene, requires=("gpu",), priority=5)
    fp64 = submit(store, scene, requires=("fp64", "big"))
    worker = Worker(store, images, renderer=renderer, tags="big", lease_seconds=LEASE)
    assert worker.claim_tags == ("big", "fp64")
    assert worker.run_once()
    assert not worker.run_once()  # nothing for it: gpu needs a tag it lacks
    done = store.get(fp64.id)
    assert done.status is JobStatus.SUCCEEDED, done.error
    assert store.get(gpu.id).status is JobStatus.QUEUED
    got, _ = read_image(images.path(done.image_key))
    want = render_reference(parse_scene(scene))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
