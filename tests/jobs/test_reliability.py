"""Regression tests for the job store's reliability issues (cursors, the queue
limit, clocks, the wake-up directory, migration logging), on every backend."""

from __future__ import annotations

import base64
import os
import sqlite3
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timedelta

import pytest
import sqlalchemy as sa

from jobs.models import InvalidCursor, QueueFull
from jobs.store import JobStore
from jobs.wakeups import SocketListener
from tests.jobs.helpers import sha, submit, tiny_scene


def _cursor(text: str) -> str:
    return base64.urlsafe_b64encode(text.encode()).decode().rstrip("=")


# -- list cursors ------------------------------------------------------------------


@pytest.mark.parametrize("seq", [str(2**63), str(2**64 + 5), "9" * 19, "1" * 40, "", "-1", "1²"])
def test_cursors_no_seq_can_have_are_invalid(store, seq):
    with pytest.raises(InvalidCursor, match="invalid cursor"):
        store.list(cursor=_cursor(f"j1:{seq}"))


def test_the_largest_seq_is_a_valid_cursor(store):
    job = submit(store)
    jobs, next_cursor = store.list(cursor=_cursor(f"j1:{2**63 - 1}"))
    assert [j.id for j in jobs] == [job.id] and next_cursor is None


# -- max_queue: the check and the insert are one step -------------------------------


def _submit_all(store: JobStore, n: int, max_queue: int, threads: int = 16):
    def one(i: int):
        scene = tiny_scene(width=16 + i)
        try:
            store.submit(scene, output_format="png", body_sha256=sha(scene), max_queue=max_queue)
            return "created"
        except QueueFull:
            return "full"

    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(one, range(n)))


def test_concurrent_submissions_never_exceed_max_queue(store_url):
    stores = [JobStore(store_url), JobStore(store_url, migrate=False)]
    try:
        with ThreadPoolExecutor(2) as pool:
            results = [r for rs in pool.map(lambda s: _submit_all(s, 30, 10), stores) for r in rs]
        assert results.count("created") == 10 and results.count("full") == 50
        assert stores[0].queue_depth() == 10
    finally:
        for s in stores:
            s.close()


def test_queue_full_names_the_depth_and_the_limit(store):
    submit(store, max_queue=1)
    with pytest.raises(QueueFull, match=r"1 jobs waiting, max_queue = 1") as info:
        submit(store, max_queue=1)
    assert (info.value.depth, info.value.max_queue) == (1, 1)
    store.claim("w", 10)  # running jobs do not count
    submit(store, max_queue=1)


def test_an_idempotent_replay_under_a_full_queue_returns_the_job(store):
    scene = tiny_scene()
    first, _ = store.submit(
        scene, output_format="png", idempotency_key="k", body_sha256=sha(scene), max_queue=1
    )
    job, created = store.submit(
        scene, output_format="png", idempotency_key="k", body_sha256=sha(scene), max_queue=1
    )
    assert not created and job.id == first.id


def test_concurrent_submissions_of_one_key_make_one_job(store_url, store):
    scene = tiny_scene()

    def one(_):
        return store.submit(scene, output_format="png", idempotency_key="k", body_sha256=sha(scene))

    with ThreadPoolExecutor(8) as pool:
        results = list(pool.map(one, range(16)))
    assert len({job.id for job, _ in results}) == 1
    assert sum(created for _, created in results) == 1
    assert store.counts()["queued"] == 1


# -- clocks: the database's, read after the lock ------------------------------------


def test_a_process_clock_running_ahead_cannot_steal_a_live_lease(store_url, monkeypatch):
    holder, thief = JobStore(store_url), JobStore(store_url, migrate=False)
    try:
        job = submit(holder)
        claim = holder.claim("holder", 30)

        class Ahead(datetime):  # this process's clock, 31 s ahead
            @classmethod
            def now(cls, tz=None):
                return datetime.now(tz) + timedelta(seconds=31)

        for name, module in list(sys.modules.items()):
            if name.startswith("jobs.") and getattr(module, "datetime", None) is datetime:
                monkeypatch.setattr(module, "datetime", Ahead)
        real_time = time.time
        monkeypatch.setattr(time, "time", lambda: real_time() + 31)
        assert thief.claim("thief", 30) is None
        assert thief.reap_expired() == 0
        assert holder.heartbeat(job.id, claim.attempt, progress=0.5, lease_seconds=30)
        assert holder.get(job.id).worker_id == "holder"
    finally:
        holder.close()
        thief.close()


def _hold_the_job_row(store: JobStore, job_id: str, seconds: float, locked: threading.Event):
    """Hold what a heartbeat must wait for: SQLite's write lock, or the job row's lock."""
    if store.backend.name == "sqlite":
        conn = sqlite3.connect(store.engine.url.database, isolation_level=None)
        conn.execute("BEGIN IMMEDIATE")
        locked.set()
        time.sleep(seconds)
        conn.execute("COMMIT")
        conn.close()
        return
    with store.engine.connect() as conn, conn.begin():
        conn.execute(sa.text("SELECT 1 FROM jobs WHERE id = :id FOR UPDATE"), {"id": job_id})
        locked.set()
        time.sleep(seconds)


def test_a_heartbeat_that_waited_for_the_lock_writes_a_live_lease(store_url):
    store, other = JobStore(store_url), JobStore(store_url, migrate=False)
    try:
        job = submit(store)
        claim = store.claim("w", 30)
        locked = threading.Event()
        holder = threading.Thread(target=_hold_the_job_row, args=(other, job.id, 1.5, locked))
        holder.start()
        assert locked.wait(10)
        # The lease (1 s) is shorter than the wait (1.5 s): counted from before the
        # wait it would have run out when written.
        assert store.heartbeat(job.id, claim.attempt, progress=0.1, lease_seconds=1.0)
        holder.join()
        assert other.claim("thief", 30) is None  # still held
    finally:
        store.close()
        other.close()


# -- the wake-up directory -------------------------------------------------------------


def test_the_wake_up_directory_must_be_this_users_own(tmp_path):
    shared = tmp_path / "world-writable"
    shared.mkdir()
    shared.chmod(0o777)
    with pytest.raises(PermissionError, match="not a private directory"):
        SocketListener(shared)
    link = tmp_path / "link"
    link.symlink_to(tmp_path)
    with pytest.raises(PermissionError, match="remove it"):
        SocketListener(link)
    if os.getuid() == 0:  # root can make a directory that another user owns
        foreign = tmp_path / "foreign"
        foreign.mkdir(mode=0o700)
        os.chown(foreign, 12345, 12345)
        with pytest.raises(PermissionError, match="uid 12345"):
            SocketListener(foreign)
    own = SocketListener(tmp_path / "own")  # made here, 0700: fine
    assert (os.stat(tmp_path / "own").st_mode & 0o777) == 0o700
    own.close()


def test_the_sqlite_wake_up_directory_is_keyed_by_user(tmp_path):
    store = JobStore(f"sqlite:///{tmp_path}/jobs.db")
    try:
        assert f"brass-wake-{os.getuid()}-" in str(store.backend._wake_dir())
        store.wait_for_work(0.01)
        assert (os.stat(store.backend._wake_dir()).st_mode & 0o777) == 0o700
    finally:
        store.close()


# -- migration logging ------------------------------------------------------------------


def test_migrating_logs_the_migrations_not_alembics_plugins(tmp_path):
    """In a fresh process (Alembic announces its plugins once per process)."""
    code = (
        "import logging, sys; logging.basicConfig(level=logging.INFO);"
        "from jobs.store import JobStore; JobStore(sys.argv[1]).close()"
    )
    url = f"sqlite:///{tmp_path}/jobs.db"
    run = subprocess.run(
        [sys.executable, "-c", code, url], capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0, run.stderr
    assert "setup plugin" not in run.stderr
    assert "Running upgrade  -> 0001" in run.stderr
