"""What the service adds on top of a render: latency, throughput, a large image.

Starts real ``brass serve`` subprocesses (uvicorn on 127.0.0.1, a free port, real
worker processes, a SQLite file in a temporary data directory) and measures:

1. Overhead per job: for a 64×64 brass sphere, the time from ``POST /v1/jobs`` to
   the PNG downloaded, minus the job's own ``render_seconds``; median and p95 over
   ``--jobs`` jobs submitted one after another (1 worker). The client polls the job
   every ``--client-poll`` seconds, which adds up to that much.
2. Throughput of small jobs (64×64) with 1 and 2 workers: ``--jobs`` jobs submitted
   at once, jobs per second from the first POST to the last job finished.
3. A 1920×1080 brass sphere end to end (POST to PNG downloaded) against a direct
   ``kernels.render.render()`` (+ PNG encoding) in this process, in the same run.

    python benchmarks/service_overhead.py            # about two minutes here
    python benchmarks/service_overhead.py --jobs 50  # quicker

The worker's idle poll interval (``BRASS_POLL_SECONDS``, default 0.5 s) bounds how
soon an idle worker sees a new job; ``--poll-seconds`` sets it for the run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.serving import clean_env, free_port, start_serve  # noqa: E402

JSON = {"Content-Type": "application/json"}


def scene(width: int, height: int) -> bytes:
    doc = json.loads((REPO / "examples" / "brass-sphere.json").read_text())
    doc["camera"].update(width=width, height=height)
    return json.dumps(doc).encode()


class Server:
    def __init__(self, data_dir: Path, workers: int, poll_seconds: float):
        self.port = free_port()
        self.log = data_dir.parent / f"serve-{self.port}.log"
        self.serve = start_serve(
            data_dir,
            workers=workers,
            port=self.port,
            env=clean_env(BRASS_POLL_SECONDS=poll_seconds, BRASS_MAX_QUEUE=100000),
            args=("--log-level", "warning"),
            log=self.log,
            cwd=REPO,  # read now: benchmarks.latency points it at a baseline's checkout
        )
        self.proc = self.serve.proc
        self.client = httpx.Client(base_url=self.serve.url, timeout=120)

    def submit(self, body: bytes) -> dict:
        r = self.client.post("/v1/jobs", content=body, headers=JSON)
        r.raise_for_status()
        return r.json()

    def wait(self, job: dict, poll: float) -> dict:
        url = job["links"]["self"]
        while (job := self.client.get(url).json())["status"] not in (
            "succeeded",
            "failed",
            "cancelled",
        ):
            time.sleep(poll)
        if job["status"] != "succeeded":
            raise SystemExit(f"job {job['id']} {job['status']}: {job.get('error')}")
        return job

    def image(self, job: dict) -> bytes:
        r = self.client.get(job["links"]["image"])
        r.raise_for_status()
        return r.content

    def round_trip(self, body: bytes, poll: float) -> tuple[float, dict]:
        t0 = time.perf_counter()
        job = self.wait(self.submit(body), poll)
        self.image(job)
        return time.perf_counter() - t0, job

    def close(self) -> None:
        self.client.close()
        self.serve.stop(timeout=120)


def _time(iso: str) -> float:
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def p95(values: list[float]) -> float:
    return statistics.quantiles(values, n=20, method="inclusive")[18]


def main() -> int:
    args = parse_args()
    small = scene(64, 64)
    rows: list[tuple[str, str]] = []
    with tempfile.TemporaryDirectory(prefix="brass-bench-") as tmp:
        tmp = Path(tmp)
        # 1. overhead per job, and 3. the large image, on one server with one worker
        server = Server(tmp / "one", 1, args.poll_seconds)
        try:
            rows += overhead_rows(server, small, args.jobs, args.client_poll)
            if not args.skip_large:
                rows += large_image(server, args.client_poll)
        finally:
            server.close()
        # 2. throughput with 1 and 2 workers
        for workers in (1, 2):
            server = Server(tmp / f"tp{workers}", workers, args.poll_seconds)
            try:
                rows += throughput_rows(server, workers, small, args.jobs, args.client_poll)
            finally:
                server.close()
    print_table(rows, args)
    return 0


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--jobs", type=int, default=200, help="jobs per measurement (default 200)")
    parser.add_argument(
        "--poll-seconds",
        type=float,
        default=0.1,
        help="the workers' idle poll (BRASS_POLL_SECONDS)",
    )
    parser.add_argument(
        "--client-poll", type=float, default=0.005, help="how often the client polls a job"
    )
    parser.add_argument(
        "--skip-large", action="store_true", help="leave out the 1920×1080 comparison"
    )
    return parser.parse_args()


def overhead_rows(server: Server, small: bytes, jobs: int, client_poll: float):
    """``jobs`` small jobs one after another (after 3 to warm up): the time from POST
    to PNG against the job's own render time."""
    for _ in range(3):  # warm-up: kernel builds, PoCL cache, first connections
        server.round_trip(small, client_poll)
    overheads, totals, renders = [], [], []
    for _ in range(jobs):
        total, job = server.round_trip(small, client_poll)
        totals.append(total)
        renders.append(job["stats"]["render_seconds"])
        overheads.append(total - job["stats"]["render_seconds"])
    return [
        ("64×64: POST → PNG, median", f"{statistics.median(totals) * 1e3:.1f} ms"),
        ("64×64: render_seconds, median", f"{statistics.median(renders) * 1e3:.1f} ms"),
        (
            "64×64: overhead (total − render), median",
            f"{statistics.median(overheads) * 1e3:.1f} ms",
        ),
        ("64×64: overhead, p95", f"{p95(overheads) * 1e3:.1f} ms"),
    ]


def throughput_rows(server: Server, workers: int, small: bytes, jobs: int, client_poll: float):
    """``jobs`` small jobs submitted at once to a server with ``workers`` workers (after
    two a worker to warm up): jobs per second and how busy the workers were."""
    for _ in range(2 * workers):
        server.round_trip(small, client_poll)
    t0 = time.perf_counter()
    submitted_jobs = [server.submit(small) for _ in range(jobs)]
    submitted = time.perf_counter() - t0
    done = [server.wait(job, 0.02) for job in submitted_jobs]
    elapsed = time.perf_counter() - t0
    busy = sum(j["stats"]["render_seconds"] for j in done)
    first = min(_time(j["started_at"]) for j in done)
    last = max(_time(j["finished_at"]) for j in done)
    w = f"{workers} worker{'s' if workers > 1 else ''}"
    return [
        (f"64×64, {w}: jobs/s, first POST → last done", f"{jobs / elapsed:.1f}"),
        (f"64×64, {w}: jobs/s, first start → last finish", f"{jobs / (last - first):.1f}"),
        (f"64×64, {w}: the {jobs} POSTs took", f"{submitted:.2f} s"),
        (
            f"64×64, {w}: rendering's share of worker time",
            f"{busy / elapsed / workers * 100:.0f} %",
        ),
    ]


def print_table(rows: list[tuple[str, str]], args: argparse.Namespace) -> None:
    width = max(len(r[0]) for r in rows)
    print(
        f"\nbrass service overhead ({args.jobs} jobs, worker poll {args.poll_seconds} s, client poll {args.client_poll} s)"
    )
    print(f"{'measurement'.ljust(width)}  value")
    print(f"{'-' * width}  {'-' * 20}")
    for name, value in rows:
        print(f"{name.ljust(width)}  {value}")


def large_image(server: Server, client_poll: float) -> list[tuple[str, str]]:
    from kernels.image import encode_image
    from kernels.render import render
    from kernels.scene import parse_scene

    body = scene(1920, 1080)
    server.round_trip(body, client_poll)  # warm-up (build of this variant is cached then)
    total, job = server.round_trip(body, client_poll)
    parsed = parse_scene(body)
    render(parsed)  # warm-up
    t0 = time.perf_counter()
    result = render(parsed)
    t1 = time.perf_counter()
    encode_image(result.image, "png")
    t2 = time.perf_counter()
    return [
        ("1920×1080: POST → PNG downloaded (service)", f"{total * 1e3:.0f} ms"),
        ("1920×1080: the job's render_seconds", f"{job['stats']['render_seconds'] * 1e3:.0f} ms"),
        ("1920×1080: direct render() in process", f"{(t1 - t0) * 1e3:.0f} ms"),
        ("1920×1080: direct render() + PNG encode", f"{(t2 - t0) * 1e3:.0f} ms"),
    ]


if __name__ == "__main__":
    sys.exit(main())
