"""Waking idle workers (:mod:`jobs.wakeups`), part of the storage contract: every
backend passes these (see ``BACKENDS`` in conftest)."""

from __future__ import annotations

import time

from jobs.store import JobStore
from tests.jobs.helpers import submit


def test_wait_for_work_wakes_on_submit_or_polls(store_url, store):
    other = JobStore(store_url, migrate=False)
    try:
        if not store.notifies:  # SQLite: sleep and tell the caller to poll
            t0 = time.monotonic()
            assert store.wait_for_work(0.05) is False
            assert time.monotonic() - t0 >= 0.05
            return
        store.wait_for_work(0.01)  # LISTEN now
        assert store.wait_for_work(0.05) is False  # nothing happened
        t0 = time.monotonic()
        submit(other)
        assert store.wait_for_work(5.0) is True
        assert time.monotonic() - t0 < 1.0
        # A release and a reaped lease wake idle workers too.
        claim = other.claim("w", 0.01)
        other.release(claim.job.id, claim.attempt)
        assert store.wait_for_work(5.0) is True
        other.claim("w", 0.01)
        time.sleep(0.05)
        assert other.reap_expired() == 1
        assert store.wait_for_work(5.0) is True
    finally:
        other.close()
