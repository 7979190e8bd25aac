"""How long a claim takes with many queued jobs, with and without tag routing.

    python -m benchmarks.claim_tags [--jobs 10000] [--database URL]

Queues ``--jobs`` plain jobs and times a claim without the tags clause (the claim
as it was), then with it (an untagged and a tagged worker); then makes every job
require ``gpu`` but one, queued last, and times a claim by a ``gpu`` worker (the first
row matches) and by an untagged one, which must pass over all of them (the worst
case: every queued row refused by :func:`jobs.routing.claimable_clause`). Each is the
median of ``--repeat`` claims, each handed back (``release``) before the next. The
default database is a SQLite file in a temporary directory.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import uuid

import sqlalchemy as sa

from jobs import leases
from jobs.schema import jobs as jobs_t
from jobs.store import JobStore

SCENE = {"version": 1}  # never rendered: only the queue is timed


def _fill(store: JobStore, n: int, requires: str) -> None:
    """``n`` queued jobs in one insert (submit's own path is one transaction each)."""
    now = store.now()
    rows = [
        {
            "id": uuid.uuid4().hex,
            "status": "queued", "priority": 1, "attempts": 0, "releases": 0,
            "max_attempts": 3, "progress": 0.0, "scene": SCENE, "output_format": "png",
            "body_sha256": "0" * 64, "expired": False, "created_at": now,
            "requires": requires, "labels": {},
        }
        for _ in range(n)
    ]  # fmt: skip
    with store.db.write() as conn:
        conn.execute(jobs_t.insert(), rows)


def _time_claims(store: JobStore, tags: tuple[str, ...], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        claim = store.claim("bench", 30, tags=tags)
        times.append(time.perf_counter() - t0)
        assert claim is not None
        store.release(claim.job.id, claim.attempt)
    return statistics.median(times)


def _measure(store: JobStore, n: int, repeat: int) -> dict[str, float]:
    with store.db.write() as conn:
        conn.execute(sa.delete(jobs_t))
    _fill(store, n, "")
    out = {}
    real = leases.claimable_clause
    leases.claimable_clause = lambda tags: sa.true()  # the claim without routing
    try:
        out["plain queue, claim without the tags clause"] = _time_claims(store, (), repeat)
    finally:
        leases.claimable_clause = real
    out["plain queue, untagged worker"] = _time_claims(store, (), repeat)
    out["plain queue, worker tagged fp64,gpu"] = _time_claims(store, ("fp64", "gpu"), repeat)
    with store.db.write() as conn:  # every job needs gpu but one, the last in order
        conn.execute(jobs_t.update().values(requires=",gpu,", priority=1))
    _fill(store, 1, "")
    out["every job needs gpu, worker tagged gpu"] = _time_claims(store, ("gpu",), repeat)
    out["every job needs gpu but the last, untagged worker (scans all)"] = _time_claims(
        store, (), repeat
    )
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--jobs", type=int, default=10_000)
    p.add_argument("--repeat", type=int, default=20)
    p.add_argument("--database", help="job store URL (default: a SQLite file)")
    args = p.parse_args(argv)
    with (
        tempfile.TemporaryDirectory() as tmp,
        JobStore(args.database or f"sqlite:///{tmp}/jobs.db") as store,
    ):
        store.register_worker("bench", lease_seconds=30)
        backend = store.backend.name
        results = _measure(store, args.jobs, args.repeat)
    print(f"{backend}, {args.jobs} queued jobs, median of {args.repeat} claims:")
    for what, seconds in results.items():
        print(f"  {what}: {seconds * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
