"""Fault injection on PostgreSQL, as real processes: ``brass worker`` processes
SIGKILLed at random while they render (and replaced), and the database server
restarted once mid-run. Every job must end ``succeeded`` or, past ``max_attempts``,
``failed`` with the reason; none lost, none succeeded twice, none holding an image
of an attempt that was not its last."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import threading
import time
from collections import Counter, defaultdict
from pathlib import Path

import pytest
import sqlalchemy as sa

from jobs.images import DatabaseImageStore
from jobs.models import JobStatus
from jobs.store import JobStore
from kernels.image import read_image
from tests.jobs.helpers import calibrated_scene, submit, tiny_scene
from tests.service.conftest import REPO, launch_worker

WORKERS = 3
KILLS = 24
RESTART_AT_KILL = 10
MAX_ATTEMPTS = 3
ENV = {
    "BRASS_LEASE_SECONDS": "1.5",
    "BRASS_IDLE_POLL_SECONDS": "0.5",
    "BRASS_TILE_ROWS": "8",
    "BRASS_SHUTDOWN_GRACE_SECONDS": "5",
}


def server_started_at(url: str):
    with JobStore(url, migrate=False) as s, s.engine.connect() as conn:
        return conn.execute(sa.text("SELECT pg_postmaster_start_time()")).scalar_one()


def restart_postgres() -> None:
    """``pg_ctl restart -m fast`` on the test cluster (scripts/start-postgres restart)."""
    subprocess.run(
        ["bash", str(REPO / "scripts" / "start-postgres"), "restart"],
        check=True,
        timeout=60,
        capture_output=True,
    )


@pytest.fixture
def restartable(postgres_url):
    """The test cluster must be the one scripts/start-postgres manages (same port)."""
    ours = subprocess.run(
        ["bash", str(REPO / "scripts" / "start-postgres"), "url"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    if sa.engine.make_url(ours).port != sa.engine.make_url(postgres_url).port:
        msg = f"{postgres_url} is not the cluster scripts/start-postgres restarts ({ours})"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)


@pytest.mark.slow
@pytest.mark.serial  # the restart drops every other test's connections
def test_sigkill_workers_and_restart_postgres_lose_no_job(
    pg_schema_url, restartable, renderer, tmp_path: Path
):
    url = pg_schema_url
    store = JobStore(url)
    medium = calibrated_scene(renderer, 0.4)  # ~60 tiles: workers are killed mid-render
    ids = [submit(store, medium, max_attempts=MAX_ATTEMPTS).id for _ in range(30)]
    ids += [submit(store, tiny_scene(16, 16), max_attempts=MAX_ATTEMPTS).id for _ in range(60)]

    procs = []  # the workers not killed (yet)
    spawned = 0

    def spawn():
        nonlocal spawned
        spawned += 1
        procs.append(launch_worker(url, tmp_path / f"render-{spawned}", env=ENV))

    for _ in range(WORKERS):
        spawn()
    rng = random.Random(1234)
    kills, kills_mid_render = 0, 0
    before_restart = server_started_at(url)
    restarted_at = None
    late: list[str] = []
    submitter = None

    def submit_late():
        # 30 more jobs, submitted through the restart (the store retries).
        s = JobStore(url, migrate=False)
        try:
            for i in range(30):
                late.append(submit(s, tiny_scene(16 + i % 4, 16)).id)
                time.sleep(0.05)
        finally:
            s.close()

    try:
        deadline = time.monotonic() + 120
        while kills < KILLS and time.monotonic() < deadline:
            time.sleep(rng.uniform(0.3, 0.9))
            alive = {w.proc.pid: w for w in procs if w.proc.poll() is None}
            busy = [
                w.pid for w in store.workers(state="active") if w.current_job and w.pid in alive
            ]
            pid = rng.choice(busy) if busy else rng.choice(sorted(alive))
            os.kill(pid, signal.SIGKILL)
            alive[pid].proc.wait(10)
            procs.remove(alive[pid])
            kills += 1
            kills_mid_render += bool(busy)
            spawn()
            if kills == RESTART_AT_KILL:
                submitter = threading.Thread(target=submit_late)
                submitter.start()
                time.sleep(0.2)
                restart_postgres()
                restarted_at = time.monotonic()
        assert kills >= 20, f"only {kills} kills in the time allowed"
        if submitter is not None:
            submitter.join(60)
        all_ids = ids + late

        def settled():
            counts = store.counts()
            return counts["queued"] == counts["running"] == 0 and counts

        end = time.monotonic() + 150
        while not (counts := settled()):
            assert time.monotonic() < end, f"jobs still unfinished: {store.counts()}"
            dead = [w for w in procs if w.proc.poll() is not None]
            assert not dead, f"a worker died by itself:\n{dead[0].output()[-3000:]}"
            time.sleep(0.25)
        survivors = [w for w in procs if w.proc.poll() is None]
        assert len(survivors) == WORKERS  # no worker died of the restart or the kills
        for w in survivors:
            w.proc.send_signal(signal.SIGTERM)
        for w in survivors:
            assert w.proc.wait(30) == 0, w.output()[-3000:]
    finally:
        for w in procs:
            if w.proc.poll() is None:
                w.proc.kill()
                w.proc.wait()

    # The server really restarted, and the run went on across it.
    assert restarted_at is not None and server_started_at(url) > before_restart
    assert len(late) == 30

    jobs = {j: store.get(j) for j in all_ids}
    assert counts["succeeded"] + counts["failed"] == len(all_ids) == sum(counts.values())
    claims = defaultdict(list)
    for c in store.claims():
        claims[c.job_id].append(c)
    images = DatabaseImageStore(store, tmp_path / "check")
    outcomes = Counter()
    for job_id, job in jobs.items():
        log = claims[job_id]
        assert [c.attempt for c in log] == list(range(1, job.attempts + 1))
        assert all(c.outcome is not None for c in log), log  # every claim ended
        ended = Counter(c.outcome for c in log)
        outcomes.update(ended)
        if job.status is JobStatus.SUCCEEDED:
            assert ended["succeeded"] == 1, log  # exactly once
            assert log[-1].outcome == "succeeded"  # by the job's last attempt...
            assert job.image_key == f"{job_id}-{job.attempts}"  # ...whose image it keeps
            _, meta = read_image(images.get_bytes(job.image_key, "exr"), "exr")
            assert meta["brass:job_id"] == job_id and meta["brass:attempt"] == job.attempts
        else:
            assert job.status is JobStatus.FAILED, job
            assert ended["succeeded"] == 0 and job.image_key is None
            assert f"max_attempts={MAX_ATTEMPTS}" in job.error and "lease expired" in job.error
    stored = list(images.keys())
    orphans = [k for k in stored if jobs[k.rsplit("-", 1)[0]].image_key != k]
    print(
        f"\nfaults: {kills} SIGKILLs ({kills_mid_render} of a worker holding a job), "
        f"1 PostgreSQL restart, {spawned} worker processes in all; {len(all_ids)} jobs: "
        f"{counts['succeeded']} succeeded, {counts['failed']} failed past max_attempts; "
        f"claims {dict(outcomes)}; {len(orphans)} orphan image(s) of lost attempts"
    )
    assert outcomes["expired"] >= 1  # the kills did take jobs from workers
    store.close()
