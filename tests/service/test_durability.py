"""Durability: stop or kill ``brass serve`` with jobs queued and running, start it
again on the same data directory: every accepted job ends ``succeeded``, once."""

from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path

import pytest

from jobs.store import JobStore
from kernels.image import read_image
from tests.service.conftest import JSON, example, wait_gone, wait_job


def submit_mix(client, heavy_doc: dict, heavy: int, small: int) -> list[str]:
    """``heavy`` slow jobs first (they start at once), then ``small`` quick ones."""
    docs = [heavy_doc] * heavy
    docs += [example("brass-sphere.json", 32 + i, 24) for i in range(small)]
    ids = []
    for doc in docs:
        r = client.post("/v1/jobs", content=json.dumps(doc).encode(), headers=JSON)
        assert r.status_code == 202, r.text
        ids.append(r.json()["id"])
    return ids


def wait_running(client, ids: list[str], n: int, timeout: float = 30) -> set[str]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        running = {
            j["id"] for j in client.get("/v1/jobs", params={"status": "running"}).json()["jobs"]
        }
        if len(running & set(ids)) >= n:
            return running
        time.sleep(0.05)
    raise AssertionError(f"fewer than {n} jobs running after {timeout} s")


def assert_all_succeeded_once(client, data_dir: Path, ids: list[str]) -> dict[str, list]:
    """Every job succeeded, with exactly one succeeded claim; no job was added or lost."""
    for job_id in ids:
        job = wait_job(client, job_id, timeout=120)
        assert job["status"] == "succeeded", job
        r = client.get(job["links"]["image"])
        assert r.status_code == 200, r.text
        pixels, _ = read_image(r.content, "png")
        assert pixels.size > 0
    listed = [j["id"] for j in client.get("/v1/jobs", params={"limit": 500}).json()["jobs"]]
    assert Counter(listed) == Counter(ids)
    with JobStore(f"sqlite:///{data_dir / 'brass.db'}", migrate=False) as store:
        claims = store.claims()
    by_job: dict[str, list] = {}
    for c in claims:
        by_job.setdefault(c.job_id, []).append(c)
    for job_id in ids:
        outcomes = [c.outcome for c in by_job[job_id]]
        assert outcomes.count("succeeded") == 1, (job_id, outcomes)
        assert outcomes[-1] == "succeeded", (job_id, outcomes)
    return by_job


def one_worker_busy(start_server, data: Path, heavy_doc: dict, grace: str):
    """A server with one worker and ``BRASS_SHUTDOWN_GRACE_SECONDS=grace``, rendering a
    heavy job with two small ones queued behind it: (server, job ids, worker pids)."""
    server = start_server(data, workers=1, env={"BRASS_SHUTDOWN_GRACE_SECONDS": grace})
    client = server.client()
    ids = submit_mix(client, heavy_doc, heavy=1, small=2)
    wait_running(client, ids, 1)
    return server, ids, server.worker_pids()


@pytest.mark.slow
def test_sigkill_everything_loses_no_job(start_server, tmp_path, heavy_doc):
    """A crash: the server and its workers die at once, leases are left behind."""
    data = tmp_path / "data"
    server = start_server(data, workers=2)
    client = server.client()
    ids = submit_mix(client, heavy_doc, heavy=2, small=4)
    running = wait_running(client, ids, 2)
    server.kill()

    again = start_server(data, workers=2)
    by_job = assert_all_succeeded_once(again.client(), data, ids)
    # The jobs that were running when the workers died were taken up again once
    # their lease ran out: their first claim expired.
    retried = [j for j in ids if by_job[j][0].outcome == "expired"]
    assert retried and set(retried) <= running
    assert again.stop() == 0


@pytest.mark.slow
def test_sigkill_server_only_workers_hand_back(start_server, tmp_path, heavy_doc):
    """SIGKILL of ``brass serve`` alone: its workers see it gone, hand back and exit."""
    data = tmp_path / "data"
    server, ids, workers = one_worker_busy(start_server, data, heavy_doc, grace="0")
    assert len(workers) == 1
    server.proc.kill()
    server.proc.wait(timeout=10)
    assert wait_gone(workers, timeout=20), "orphan worker still running"

    again = start_server(data, workers=1)
    by_job = assert_all_succeeded_once(again.client(), data, ids)
    assert by_job[ids[0]][0].outcome == "released"  # handed back, not left to expire
    assert again.stop() == 0


@pytest.mark.slow
def test_sigterm_stops_cleanly(start_server, tmp_path, heavy_doc):
    """SIGTERM: the API stops, the workers finish or hand back their jobs, exit status 0."""
    data = tmp_path / "data"
    server, ids, workers = one_worker_busy(start_server, data, heavy_doc, grace="0.2")
    t0 = time.monotonic()
    assert server.stop(timeout=30) == 0
    assert time.monotonic() - t0 < 15
    assert wait_gone(workers, timeout=5)
    log = server.output()
    assert "Traceback" not in log, log[-3000:]

    again = start_server(data, workers=1)
    by_job = assert_all_succeeded_once(again.client(), data, ids)
    assert by_job[ids[0]][0].outcome in ("released", "succeeded")
    assert again.stop() == 0
