"""A real ``brass serve`` whose image directory stops taking files, then mends.

Tests run as root, where ``chmod`` does not stop a write: the images directory is
moved aside and a plain file put in its place, which fails every write below it
for root too (ENOTDIR), as an unmounted or vanished volume would.
"""

from __future__ import annotations

import time

import pytest

from tests.jobs.test_storage_faults import broken, repair
from tests.service.conftest import example, wait_job

pytestmark = pytest.mark.slow


def test_jobs_wait_for_storage_and_healthz_says_why(start_server, tmp_path):
    data = tmp_path / "data"
    server = start_server(data, env={"BRASS_MAX_ATTEMPTS": "1"})
    http = server.client()
    images = data / "images"
    deadline = time.monotonic() + 60  # storage goes bad under a running worker
    while not http.get("/v1/workers", params={"state": "active"}).json()["workers"]:
        assert time.monotonic() < deadline, server.output()[-4000:]
        time.sleep(0.1)
    try:
        with broken(images):
            ids = []
            for _ in range(4):
                r = http.post("/v1/jobs", json=example("brass-sphere.json", 32, 24))
                assert r.status_code == 202, r.text
                ids.append(r.json()["id"])
            deadline = time.monotonic() + 60
            while "waiting for storage" not in str(http.get(f"/v1/jobs/{ids[0]}").json()["error"]):
                assert time.monotonic() < deadline, server.output()[-4000:]
                time.sleep(0.1)
            health = http.get("/healthz")
            assert health.status_code == 503
            assert health.json()["storage"].startswith(f"{images} is not writable")
            (worker,) = http.get("/v1/workers").json()["workers"]
            assert worker["healthy"] is False and str(images) in worker["problem"]
            time.sleep(3)  # a while broken: nothing may fail meanwhile
            jobs = [http.get(f"/v1/jobs/{i}").json() for i in ids]
            assert [j["status"] for j in jobs] == ["queued"] * 4, jobs
        # Mended: every job succeeds, though max_attempts is 1.
        for job_id in ids:
            done = wait_job(http, job_id, timeout=120)
            assert done["status"] == "succeeded" and done["error"] is None, done
            assert http.get(f"/v1/jobs/{job_id}/image").status_code == 200
        assert http.get("/healthz").status_code == 200
        (worker,) = http.get("/v1/workers").json()["workers"]
        assert worker["healthy"] is True and worker["problem"] is None
    finally:
        repair(images)
