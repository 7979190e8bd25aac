"""Host-side steps of scripts/check-container (run with the test environment's python).

    container_helper.py create SCHEMA      # a fresh schema in BRASS_TEST_POSTGRES_URL; prints
                                           # the URL whose search_path is that schema
    container_helper.py drop SCHEMA        # drop it again
    container_helper.py check-png PATH     # a PNG with a header and a non-empty size
    container_helper.py render-job URL SCENE OUT N
        # wait for the API at URL and N active workers, submit SCENE (BRASS_TOKEN is
        # the bearer token), wait for success, fetch the PNG to OUT and check it

Exits non-zero, with the reason, on any failure.
"""

from __future__ import annotations

import json
import os
import re
import struct
import sys
import time
from pathlib import Path

PG_ENV = "BRASS_TEST_POSTGRES_URL"
SCHEMA_NAME = re.compile(r"^[a-z_][a-z0-9_]{0,62}$")  # only names this script makes


def fail(msg: str) -> None:
    sys.exit(f"check-container: FAILED: {msg}")


def _admin():
    import sqlalchemy as sa

    return sa.create_engine(os.environ[PG_ENV], poolclass=sa.pool.NullPool)


def _schema(name: str) -> str:
    if not SCHEMA_NAME.match(name):
        fail(f"bad schema name {name!r}")
    return name


def create(name: str) -> None:
    from sqlalchemy.engine import make_url

    with _admin().begin() as conn:
        conn.exec_driver_sql(f"CREATE SCHEMA {_schema(name)}")
    url = make_url(os.environ[PG_ENV]).update_query_dict({"options": f"-csearch_path={name}"})
    print(url.render_as_string(hide_password=False))


def drop(name: str) -> None:
    with _admin().begin() as conn:
        conn.exec_driver_sql("SET LOCAL lock_timeout = '10s'")
        conn.exec_driver_sql(f"DROP SCHEMA IF EXISTS {_schema(name)} CASCADE")


def check_png(path: Path, expect: tuple[int, int] | None = None) -> None:
    data = path.read_bytes() if path.exists() else b""
    if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        fail(f"{path} is not a PNG ({len(data)} bytes)")
    width, height = struct.unpack(">II", data[16:24])
    if not width or not height or (expect and (width, height) != expect):
        fail(f"{path}: a {width}x{height} PNG, expected {expect}")
    print(f"check-container: {path.name}: PNG {width}x{height}, {len(data)} bytes", file=sys.stderr)


def _wait(what: str, timeout: float, probe):
    deadline = time.monotonic() + timeout
    while True:
        try:
            result = probe()
        except Exception as exc:  # not up yet: connection refused, 5xx while migrating
            result, last = None, exc
        else:
            last = result
        if result:
            return result
        if time.monotonic() > deadline:
            fail(f"{what}: not after {timeout:.0f} s (last: {last!r})")
        time.sleep(0.5)


def render_job(url: str, scene: Path, out: Path, n_workers: int) -> None:
    import httpx

    token = os.environ.get("BRASS_TOKEN")
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    with httpx.Client(base_url=url, headers=headers, timeout=30) as client:
        _wait("the API's /healthz", 120, lambda: client.get("/healthz").status_code == 200)
        if client.get("/v1/jobs", headers={"Authorization": ""}).status_code != 401:
            fail("the API answered /v1/jobs without its token")

        def active():
            workers = client.get("/v1/workers", params={"state": "active"}).json()["workers"]
            return workers if len(workers) >= n_workers else None

        workers = _wait(f"{n_workers} active workers", 120, active)
        print(f"check-container: workers {[w['id'] for w in workers]}", file=sys.stderr)
        doc = json.loads(scene.read_text())
        r = client.post("/v1/jobs", content=json.dumps(doc), headers={"Content-Type": "application/json"})  # fmt: skip
        if r.status_code != 202:
            fail(f"POST /v1/jobs: {r.status_code} {r.text[:500]}")
        job_id = r.json()["id"]
        t0 = time.monotonic()

        def finished():
            job = client.get(f"/v1/jobs/{job_id}").json()
            return job if job["status"] in ("succeeded", "failed", "cancelled") else None

        job = _wait(f"job {job_id} to finish", 300, finished)
        if job["status"] != "succeeded":
            fail(f"job {job_id} {job['status']}: {job.get('error')}")
        print(
            f"check-container: job {job_id} succeeded in {time.monotonic() - t0:.1f} s "
            f"(attempts {job['attempts']})",
            file=sys.stderr,
        )
        r = client.get(f"/v1/jobs/{job_id}/image")
        if r.status_code != 200 or r.headers.get("content-type") != "image/png":
            fail(f"GET image: {r.status_code} {r.headers.get('content-type')}")
        out.write_bytes(r.content)
        done = [w for w in client.get("/v1/workers").json()["workers"] if w["jobs_done"]]
        if not done:
            fail("no worker reports a job done")
    cam = doc["camera"]
    check_png(out, (cam["width"], cam["height"]))


def main(argv: list[str]) -> None:
    match argv:
        case ["create", name]:
            create(name)
        case ["drop", name]:
            drop(name)
        case ["check-png", path]:
            check_png(Path(path))
        case ["render-job", url, scene, out, n]:
            render_job(url, Path(scene), Path(out), int(n))
        case _:
            fail(f"usage: see {__file__}'s docstring (got {argv})")


if __name__ == "__main__":
    main(sys.argv[1:])
