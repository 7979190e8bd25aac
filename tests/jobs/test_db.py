"""Transient database errors are retried (:mod:`jobs.db`), and a retry whose commit
went through finds its own outcome; part of the storage contract: every backend
passes these (see ``BACKENDS`` in conftest)."""

from __future__ import annotations

import contextlib

import pytest
import tenacity

from jobs.models import JobStatus
from tests.jobs.helpers import submit

LEASE = 10.0


def test_transient_errors_are_retried(store, monkeypatch):
    from sqlalchemy.exc import OperationalError

    store.db.retry_wait = tenacity.wait_fixed(0.01)
    calls = []

    def flaky(retrying):
        calls.append(retrying)
        if len(calls) < 3:
            raise OperationalError("SELECT 1", {}, Exception("server closed the connection"),
                                   connection_invalidated=True)  # fmt: skip
        return "ok"

    assert store.db.run(flaky) == "ok"
    assert calls == [False, True, True]
    store.db.retry_seconds = 0.0  # no budget: the error is raised
    calls.clear()
    with pytest.raises(OperationalError):
        store.db.run(flaky)

    def broken(_):  # not transient: raised at once
        raise OperationalError("SELECT 1", {}, Exception("syntax"))

    if store.backend.name == "sqlite":
        with pytest.raises(OperationalError):
            store.db.run(broken)


def test_a_retried_finish_whose_commit_went_through_reports_success(store, monkeypatch):
    """The connection drops after the commit: the retry finds its own outcome."""
    from sqlalchemy.exc import OperationalError

    store.db.retry_wait = tenacity.wait_fixed(0.01)
    job = submit(store)
    claim = store.claim("w", LEASE)
    real, calls = store.leases._finish_once, []

    def commit_then_drop(*args):
        calls.append(1)
        result = real(*args)
        if len(calls) == 1:
            raise OperationalError("COMMIT", {}, Exception("lost"), connection_invalidated=True)
        return result

    monkeypatch.setattr(store.leases, "_finish_once", commit_then_drop)
    assert store.complete(job.id, claim.attempt, stats={}, image_key="k")
    assert len(calls) == 1  # the retry read the claims log instead of writing again
    assert store.get(job.id).status is JobStatus.SUCCEEDED


def test_a_retried_submit_whose_commit_went_through_keeps_one_job(store, monkeypatch):
    from sqlalchemy.exc import OperationalError

    store.db.retry_wait = tenacity.wait_fixed(0.01)
    real_write, calls = store.db.write, []

    @contextlib.contextmanager
    def commit_then_drop():
        with real_write() as conn:
            yield conn
        calls.append(1)
        if len(calls) == 1:
            raise OperationalError("COMMIT", {}, Exception("lost"), connection_invalidated=True)

    monkeypatch.setattr(store.db, "write", commit_then_drop)
    job = submit(store)
    assert store.counts()["queued"] == 1 and store.get(job.id) == job
