"""Events latency: a job's state change to its receipt by an SSE client, and a
finished job to its webhook's arrival; p50 and p95 (target: SSE p95 <= 50 ms).

Starts a real ``brass serve --workers 0`` (uvicorn on 127.0.0.1, a free port) over
a SQLite file in a temporary directory, or ``--database URL`` (PostgreSQL). This
process plays the worker on the same database (a ``JobStore`` of its own, as a
worker process has), follows ``GET /v1/events`` with httpx-sse in a thread, and
runs a webhook receiver on loopback:

1. SSE: ``--events`` submissions one after another (``--gap`` s apart); each
   latency is from just before ``JobStore.submit`` (its commit included) to the
   ``status`` event's arrival.
2. Webhooks: ``--webhooks`` jobs with a ``notify_url``, claimed and completed here;
   from just before ``complete`` to the POST's arrival at the receiver.

    python benchmarks/events.py                      # SQLite, about 30 s
    python benchmarks/events.py --database postgresql+psycopg://brass@127.0.0.1:5449/brass
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
from httpx_sse import connect_sse

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.serving import clean_env, serving  # noqa: E402
from jobs.store import JobStore  # noqa: E402

SECRET = "whsec_" + "QnJhc3MgYmVuY2htYXJrIHdlYmhvb2sgc2VjcmV0IDMyYg=="


def scene() -> dict:
    return json.loads((REPO / "examples" / "brass-sphere.json").read_text())


class Follower:
    """Follows /v1/events; ``arrived[(job id, status)]`` = monotonic time of receipt."""

    def __init__(self, url: str):
        self.arrived: dict[tuple[str, str], float] = {}
        self.ready = threading.Event()
        self.client = httpx.Client(base_url=url, timeout=httpx.Timeout(10, read=None))
        threading.Thread(target=self._run, daemon=True).start()
        self.ready.wait(10)

    def _run(self) -> None:
        with connect_sse(self.client, "GET", "/v1/events") as source:
            self.ready.set()
            for sse in source.iter_sse():
                data = json.loads(sse.data)
                self.arrived.setdefault((data["id"], data["status"]), time.monotonic())


class Receiver:
    def __init__(self):
        self.arrived: dict[str, float] = {}
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers["Content-Length"]))
                receiver.arrived[json.loads(body)["data"]["id"]] = time.monotonic()
                self.send_response(204)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/hook"
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()


def wait_for(table: dict, key, timeout: float = 30.0) -> float:
    deadline = time.monotonic() + timeout
    while key not in table:
        if time.monotonic() > deadline:
            raise SystemExit(f"no arrival of {key} in {timeout} s")
        time.sleep(0.0005)
    return table[key]


def sse_latencies(store: JobStore, follower: Follower, n: int, gap: float) -> list[float]:
    out = []
    for i in range(n):
        doc = scene()
        t0 = time.monotonic()
        job, _ = store.submit(doc, output_format="png", body_sha256=f"{i:064x}")
        out.append(wait_for(follower.arrived, (job.id, "queued")) - t0)
        time.sleep(gap)
    return out


def webhook_latencies(store: JobStore, receiver: Receiver, n: int) -> list[float]:
    out = []
    for i in range(n):
        job, _ = store.submit(
            scene(),
            output_format="png",
            body_sha256=f"w{i:063x}",
            notify_url=receiver.url,
            priority=1,  # claimed before the SSE part's queued jobs
        )
        claim = store.claim("benchmark", lease_seconds=60)
        assert claim.job.id == job.id
        t0 = time.monotonic()
        assert store.complete(job.id, claim.attempt, stats={}, image_key="none")
        out.append(wait_for(receiver.arrived, job.id) - t0)
    return out


def summary(name: str, values: list[float]) -> str:
    ms = sorted(v * 1000 for v in values)
    p95 = ms[min(len(ms) - 1, round(0.95 * (len(ms) - 1)))]
    return f"| {name} | {len(ms)} | {statistics.median(ms):.1f} | {p95:.1f} | {ms[-1]:.1f} |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--database", help="default: a SQLite file in a temporary directory")
    ap.add_argument("--events", type=int, default=200)
    ap.add_argument("--gap", type=float, default=0.02)
    ap.add_argument("--webhooks", type=int, default=50)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        data.mkdir()
        database = args.database or f"sqlite:///{data / 'brass.db'}"
        env = clean_env(
            BRASS_WEBHOOK_SECRET=SECRET,
            BRASS_WEBHOOK_ALLOWED_SCHEMES="http",
            BRASS_WEBHOOK_ALLOWED_HOSTS="127.0.0.1",
            BRASS_MAX_QUEUE=100000,
        )
        with serving(data, database=database, env=env, log=Path(tmp) / "serve.log") as server:
            store = JobStore(database)
            follower, receiver = Follower(server.url), Receiver()
            time.sleep(0.5)
            sse = sse_latencies(store, follower, args.events, args.gap)
            hooks = webhook_latencies(store, receiver, args.webhooks)
    print(f"database: {database.split(':')[0]}")
    print("| latency | n | p50 ms | p95 ms | max ms |\n|---|---|---|---|---|")
    print(summary("state change -> SSE client", sse))
    print(summary("job finished -> webhook received", hooks))


if __name__ == "__main__":
    main()
