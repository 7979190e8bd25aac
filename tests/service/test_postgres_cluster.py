"""Many hosts on one PostgreSQL, as real processes: two ``brass serve --workers 0``
API processes and three ``brass worker`` processes, each with a data directory of
its own (nothing shared but the database), as on separate machines."""

from __future__ import annotations

import json
import os
import signal
import socket
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor

import pytest
import sqlalchemy as sa

from jobs.store import JobStore
from kernels.image import read_image
from tests.jobs.helpers import tiny_scene, wait_for
from tests.service.conftest import JSON

JOBS = 300


def scene(i: int) -> dict:
    """16x16, each job its own picture (the light moves)."""
    doc = tiny_scene(16, 16)
    doc["lights"][0]["position"] = [3 - (i % 7), 3, 3]
    return doc


def workers_by_state(client) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for w in client.get("/v1/workers").json()["workers"]:
        out.setdefault(w["state"], []).append(w)
    return out


@pytest.mark.slow
def test_two_apis_three_workers_300_jobs_each_image_from_the_other_api(
    start_server, start_worker, pg_schema_url, tmp_path
):
    db = ("--database", pg_schema_url)
    apis = [start_server(tmp_path / f"api-{n}", workers=0, args=db) for n in "ab"]
    clients = [api.client() for api in apis]
    workers = [start_worker(pg_schema_url, tmp_path / f"render-{i}") for i in range(3)]
    wait_for(
        lambda: len(workers_by_state(clients[0]).get("active", [])) == 3, 60,
        what="3 active workers", interval=0.1,
    )  # fmt: skip

    # 300 jobs, half through each API, from 4 client threads.
    def post(i: int) -> tuple[str, int]:
        r = clients[i % 2].post("/v1/jobs", content=json.dumps(scene(i)).encode(), headers=JSON)
        assert r.status_code == 202, r.text
        return r.json()["id"], i

    t0 = time.monotonic()
    with ThreadPoolExecutor(4) as pool:
        accepted = dict(pool.map(post, range(JOBS)))
    assert len(accepted) == JOBS

    def all_succeeded():
        page = clients[1].get("/v1/jobs", params={"status": "succeeded", "limit": 500}).json()
        return len(page["jobs"]) == JOBS

    wait_for(all_succeeded, 120, interval=0.25, what=f"{JOBS} jobs to succeed")
    elapsed = time.monotonic() - t0
    print(
        f"\n{JOBS} jobs through 2 APIs on 3 workers: {elapsed:.1f} s, {JOBS / elapsed:.0f} jobs/s"
    )

    # Every job succeeded exactly once, at its first attempt, none failed or doubled.
    with JobStore(pg_schema_url, migrate=False) as store:
        claims = store.claims()
        counts = store.counts()
        image_keys = sorted(store.db.all(sa.text("SELECT image_key FROM images")))
    assert counts == {"queued": 0, "running": 0, "succeeded": JOBS, "failed": 0, "cancelled": 0}
    assert Counter(c.job_id for c in claims) == dict.fromkeys(accepted, 1)
    assert all(c.outcome == "succeeded" and c.attempt == 1 for c in claims)
    rendered_by = Counter(c.worker_id for c in claims)
    assert len(rendered_by) >= 2, rendered_by  # the work was shared
    assert [k for (k,) in image_keys] == sorted(f"{j}-1" for j in accepted)

    # Each image from the API that did not take the job (nor render it: APIs have no
    # workers); the picture is the job's own.
    pictures: dict[int, set[bytes]] = {}  # light position -> the images with it
    for job_id, i in accepted.items():
        other = clients[1 - i % 2]
        r = other.get(f"/v1/jobs/{job_id}/image")
        assert r.status_code == 200 and r.headers["content-type"] == "image/png", r.text
        pixels, meta = read_image(r.content, "png")
        assert pixels.shape == (16, 16, 3) and meta["brass:job_id"] == job_id
        pictures.setdefault(i % 7, set()).add(pixels.tobytes())
    assert all(len(p) == 1 for p in pictures.values())  # the same scene, the same image
    assert len(set().union(*pictures.values())) == 7  # and each job its own scene's
    exr = clients[0].get(f"/v1/jobs/{next(iter(accepted))}/image", params={"format": "exr"})
    assert exr.status_code == 200 and exr.content.startswith(b"v/1\x01")

    # Nothing on disk but caches: no worker wrote a file, each API cached its own.
    for w in workers:
        assert not list(w.data_dir.rglob("*.exr")) and not list(w.data_dir.rglob("*.png"))
    for api in apis:
        cached = list((api.data_dir / "image-cache").rglob("image.png"))
        assert len(cached) == JOBS // 2
        assert not (api.data_dir / "brass.db").exists()

    # The registry: 3 workers on this host, the jobs they did, their devices.
    active = workers_by_state(clients[1])["active"]
    assert len(active) == 3
    assert sum(w["jobs_done"] for w in active) == JOBS
    assert {w["id"]: w["jobs_done"] for w in active} == dict(rendered_by)
    assert {w["host"] for w in active} == {socket.gethostname()}
    assert {w["pid"] for w in active} == {w.proc.pid for w in workers}
    assert all(w["device"] and w["current_job"] is None for w in active)

    # A worker stopped cleanly is "stopped"; one killed is "lost" once its lease
    # (3 s here) has run out.
    workers[0].proc.send_signal(signal.SIGTERM)
    assert workers[0].proc.wait(30) == 0
    os.kill(workers[1].proc.pid, signal.SIGKILL)
    workers[1].proc.wait(10)
    states = wait_for(
        lambda: (s := workers_by_state(clients[0])) and len(s.get("lost", [])) == 1 and s,
        15,
        what="the killed worker to be lost",
    )
    assert [w["pid"] for w in states["stopped"]] == [workers[0].proc.pid]
    assert [w["pid"] for w in states["lost"]] == [workers[1].proc.pid]
    assert [w["pid"] for w in states["active"]] == [workers[2].proc.pid]
