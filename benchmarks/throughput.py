"""Small-job throughput with 1, 2 and 4 worker processes, on PostgreSQL and SQLite,
and the per-job costs that a many-host model needs (docs/scaling.md).

Real processes: ``brass worker`` subprocesses on a fresh database (a temporary SQLite
file, or a fresh schema on the PostgreSQL at ``BRASS_TEST_POSTGRES_URL`` /
``--postgres``), one ``brass serve --workers 0`` for the API costs.

1. Throughput: for each backend and worker count, the workers are started and wait
   (registered, idle); then ``--jobs`` 16x16 jobs are submitted through the store
   from this process, and jobs/s is ``jobs / (last finished_at - first created_at)``.
   The CPU seconds the workers and the PostgreSQL server processes used in that
   window are read from /proc, per job.
2. Per-job costs in one process, no contention: claim, render, image write,
   complete (and submit), median milliseconds and SQL statements / commits each.
3. API costs on PostgreSQL: POST /v1/jobs, and GET .../image (PNG converted from the
   master in the database on first request, then from the host's cache); wall
   milliseconds and the API process's CPU milliseconds per request.

    export BRASS_TEST_POSTGRES_URL=$(bash scripts/start-postgres)
    python benchmarks/throughput.py                # about two minutes here
    python benchmarks/throughput.py --jobs 200 --workers 1 2
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import httpx
import sqlalchemy as sa

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.serving import clean_env, start_serve  # noqa: E402
from jobs.images import open_image_store  # noqa: E402
from jobs.store import JobStore  # noqa: E402
from tests.jobs.helpers import sha, tiny_scene  # noqa: E402

TICKS = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pids) -> float:
    total = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / TICKS  # utime + stime
    return total


def postgres_pids() -> list[int]:
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if (p / "comm").read_text().strip() == "postgres":
                    pids.append(int(p.name))
            except OSError:
                pass
    return pids


def pg_cpu() -> float:
    """CPU seconds of every postgres process now alive (backends come and go: the
    workers' connections are pooled and live as long as the run)."""
    return cpu_seconds(postgres_pids())


class Schema:
    """A fresh schema on the PostgreSQL at ``url`` (dropped on exit)."""

    def __init__(self, url: str):
        self.admin = sa.create_engine(url, poolclass=sa.pool.NullPool)
        self.name = f"bench_{uuid.uuid4().hex[:10]}"
        with self.admin.begin() as conn:
            conn.exec_driver_sql(f"CREATE SCHEMA {self.name}")
        self.url = (
            sa.engine.make_url(url)
            .update_query_dict({"options": f"-csearch_path={self.name}"})
            .render_as_string(hide_password=False)
        )

    def drop(self) -> None:
        with self.admin.begin() as conn:
            conn.exec_driver_sql(f"DROP SCHEMA {self.name} CASCADE")
        self.admin.dispose()


def env(**extra) -> dict:
    """The processes' environment: no BRASS_* from this one's, unbuffered output."""
    return clean_env(PYTHONUNBUFFERED=1, **extra)


def start_workers(url: str, n: int, tmp: Path) -> list[subprocess.Popen]:
    procs = []
    for i in range(n):
        d = tmp / f"w{i}-{uuid.uuid4().hex[:6]}"
        d.mkdir()
        log = open(d / "worker.log", "wb")  # noqa: SIM115
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "service", "worker", "--database", url]
                + ["--data-dir", str(d), "--log-level", "warning"],
                cwd=REPO,
                env=env(),
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        )
    return procs


def stop(procs) -> None:
    for p in procs:
        p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()


def throughput(url: str, workers: int, jobs: int, tmp: Path) -> dict:
    store = JobStore(url)
    procs = start_workers(url, workers, tmp)
    try:
        deadline = time.monotonic() + 90
        while len(store.workers(state="active")) < workers:
            assert time.monotonic() < deadline, "workers did not start"
            assert all(p.poll() is None for p in procs), "a worker exited"
            time.sleep(0.1)
        time.sleep(0.5)  # idle, waiting
        cpu0, pg0 = cpu_seconds(p.pid for p in procs), pg_cpu()
        scene = tiny_scene(16, 16)
        for _ in range(jobs):
            store.submit(scene, output_format="png", body_sha256=sha(scene))
        while store.counts()["succeeded"] < jobs:
            time.sleep(0.02)
        cpu1, pg1 = cpu_seconds(p.pid for p in procs), pg_cpu()
        done, _ = store.list(limit=jobs, include_scene=False)
        first = min(j.created_at for j in done)
        last = max(j.finished_at for j in done)
        per_worker = {w.id: w.jobs_done for w in store.workers()}
    finally:
        stop(procs)
        store.close()
    seconds = (last - first).total_seconds()
    return {
        "workers": workers,
        "jobs": jobs,
        "seconds": seconds,
        "jobs_per_s": jobs / seconds,
        "worker_cpu_ms_per_job": 1e3 * (cpu1 - cpu0) / jobs,
        "db_cpu_ms_per_job": 1e3 * (pg1 - pg0) / jobs if url.startswith("postgresql") else None,
        "spread": sorted(per_worker.values(), reverse=True),
    }


class StatementCounter:
    def __init__(self, engine):
        self.statements = self.commits = 0
        sa.event.listen(engine, "before_cursor_execute", self._stmt)
        sa.event.listen(engine, "commit", self._commit)

    def _stmt(self, *a, **k):
        self.statements += 1

    def _commit(self, *a, **k):
        self.commits += 1

    def take(self) -> tuple[int, int]:
        out = (self.statements, self.commits)
        self.statements = self.commits = 0
        return out


def per_job_costs(url: str, n: int, tmp: Path) -> dict:
    from kernels.render import Renderer
    from kernels.scene import parse_scene

    store = JobStore(url)
    images = open_image_store(store, tmp / f"costs-{uuid.uuid4().hex[:6]}")
    renderer = Renderer()
    counter = StatementCounter(store.engine)
    store.register_worker("bench", lease_seconds=30)
    scene = tiny_scene(16, 16)
    parsed = parse_scene(scene)
    renderer.render(parsed)  # build
    timings: dict[str, list[float]] = {k: [] for k in ("submit", "claim", "render", "image", "complete")}  # fmt: skip
    sql: dict[str, tuple[int, int]] = {}

    def timed(name, fn):
        counter.take()
        t0 = time.perf_counter()
        out = fn()
        timings[name].append(time.perf_counter() - t0)
        sql[name] = counter.take()
        return out

    for _ in range(n):
        timed("submit", lambda: store.submit(scene, output_format="png", body_sha256=sha(scene)))
        claim = timed("claim", lambda: store.claim("bench", 30))
        result = timed("render", lambda: renderer.render(parsed))
        meta = {"brass:job_id": claim.job.id, "brass:attempt": claim.attempt}
        key = timed("image", lambda c=claim, r=result, m=meta: images.put(c.job.id, c.attempt, r.image, m))  # fmt: skip
        timed(
            "complete",
            lambda c=claim, k=key, r=result: store.complete(
                c.job.id, c.attempt, stats=r.stats, image_key=k
            ),  # fmt: skip
        )
    store.close()
    return {
        name: {
            "median_ms": 1e3 * statistics.median(t),
            "statements": sql[name][0],
            "commits": sql[name][1],
        }
        for name, t in timings.items()
    }


def api_costs(url: str, n: int, tmp: Path) -> dict:
    server = start_serve(
        tmp / "api",
        database=url,
        env=env(BRASS_MAX_QUEUE=100000),
        args=("--log-level", "warning"),
        log=tmp / "api.log",
    )
    proc = server.proc
    client = httpx.Client(base_url=server.url, timeout=60)
    try:
        client.get("/healthz")  # this client's connection, opened before what is measured
        with JobStore(url, migrate=False) as store:
            done, _ = store.list(status="succeeded", limit=n, include_scene=False)
        body = json.dumps(tiny_scene(16, 16)).encode()
        out = {}

        def measure(name, requests):
            walls = []
            cpu0 = cpu_seconds([proc.pid])
            for method, path, kw in requests:
                t0 = time.perf_counter()
                r = client.request(method, path, **kw)
                walls.append(time.perf_counter() - t0)
                assert r.status_code < 300, r.text
            cpu1 = cpu_seconds([proc.pid])
            out[name] = {
                "requests": len(walls),
                "median_ms": 1e3 * statistics.median(walls),
                "api_cpu_ms": 1e3 * (cpu1 - cpu0) / len(walls),
            }

        post = ("POST", "/v1/jobs", {"content": body, "headers": {"Content-Type": "application/json"}})  # fmt: skip
        measure("POST /v1/jobs", [post] * n)
        images = [("GET", f"/v1/jobs/{j.id}/image", {}) for j in done]
        measure("GET image (PNG, first: from the database, converted)", images)
        measure("GET image (PNG, again: this host's cache)", images)
        measure("GET /v1/jobs/{id}", [("GET", f"/v1/jobs/{j.id}", {}) for j in done])
    finally:
        client.close()
        server.stop()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", type=int, default=400, help="jobs per throughput run")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--postgres", default=os.environ.get("BRASS_TEST_POSTGRES_URL"))
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args()
    if not args.postgres:
        sys.exit("no PostgreSQL: export BRASS_TEST_POSTGRES_URL=$(bash scripts/start-postgres)")

    results: dict = {"cpus": os.cpu_count(), "throughput": [], "costs": {}, "api": {}}
    with tempfile.TemporaryDirectory(prefix="brass-throughput-") as tmpdir:
        tmp = Path(tmpdir)
        for backend in ("postgresql", "sqlite"):
            for n in args.workers:
                if backend == "postgresql":
                    schema = Schema(args.postgres)
                    url = schema.url
                else:
                    schema, url = None, f"sqlite:///{tmp}/tp-{n}-{uuid.uuid4().hex[:6]}.db"
                try:
                    r = throughput(url, n, args.jobs, tmp)
                finally:
                    if schema:
                        schema.drop()
                r["backend"] = backend
                results["throughput"].append(r)
                db = f", db {r['db_cpu_ms_per_job']:.2f}" if r["db_cpu_ms_per_job"] else ""
                print(
                    f"{backend:10} {n} worker(s): {r['jobs_per_s']:6.1f} jobs/s "
                    f"(cpu ms/job: workers {r['worker_cpu_ms_per_job']:.2f}{db}; "
                    f"jobs per worker {r['spread']})",
                    flush=True,
                )
        for backend in ("postgresql", "sqlite"):
            schema = Schema(args.postgres) if backend == "postgresql" else None
            url = schema.url if schema else f"sqlite:///{tmp}/costs.db"
            try:
                results["costs"][backend] = per_job_costs(url, 200, tmp)
                if schema:
                    # leave the 200 rendered jobs for the API measurements
                    results["api"] = api_costs(url, 200, tmp)
            finally:
                if schema:
                    schema.drop()
            for name, c in results["costs"][backend].items():
                print(
                    f"{backend:10} {name:9} {c['median_ms']:7.2f} ms  "
                    f"{c['statements']} statements, {c['commits']} commit(s)"
                )
        for name, c in results["api"].items():
            print(f"API {name:55} {c['median_ms']:6.2f} ms wall, {c['api_cpu_ms']:6.2f} ms API CPU")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()
