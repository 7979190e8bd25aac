"""Frames and tiles as tasks: an animation's wall time and per-frame overhead by
backend and worker count, and a big frame in tiles (docs/benchmarks.md, "Frames";
docs/scaling.md, "Frames").

Real ``brass worker`` subprocesses on a fresh database (a temporary SQLite file, or a
fresh schema on the PostgreSQL at ``BRASS_TEST_POSTGRES_URL`` / ``--postgres``).

1. Animation: ``--frames`` frames of 640x360 (the brass sphere moving; 1 spp), one
   job. The workers are started and idle; then the job is submitted and its tasks
   read back when it has succeeded. Wall time: first claim to last frame stored.
   Per-frame overhead beyond rendering, from each task's database times: inside the
   task (claim to completion, less the render: scene, frame's scene, EXR encode,
   image store, completion) plus the gap between a worker's completion and its next
   claim (the claim itself). Lost frames (not succeeded) and duplicated ones (more
   than one stored image or succeeded claim for a frame) are counted.
2. A big frame (``--side`` square, ``--spp``) on SQLite: untiled with one worker,
   then in ``--tile-rows`` tiles with 1 and 2 workers; wall time (submit to
   succeeded) and the assembly's own seconds (``stats.assemble_seconds``).

    export BRASS_TEST_POSTGRES_URL=$(bash scripts/start-postgres)
    python benchmarks/frames.py                      # 240 frames; a 16384² frame at 4 spp
    python benchmarks/frames.py --frames 60 --side 4096 --skip-big
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import sqlalchemy as sa

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.throughput import Schema, env, stop  # noqa: E402
from jobs.schema import claims as claims_t  # noqa: E402
from jobs.schema import images as images_t  # noqa: E402
from jobs.schema import tasks as tasks_t  # noqa: E402
from jobs.store import JobStore  # noqa: E402
from kernels.scene import parse_scene  # noqa: E402
from tests.jobs.helpers import sha  # noqa: E402


def start_workers(url: str, n: int, tmp: Path, extra: dict | None = None) -> list:
    """``n`` ``brass worker`` processes on ``url``, with ``extra`` BRASS_* settings; one
    data directory (on SQLite it holds the images every worker reads: one host)."""
    procs = []
    d = Path(tempfile.mkdtemp(prefix="workers-", dir=tmp))
    for i in range(n):
        with open(d / f"worker{i}.log", "wb") as log:
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-m", "service", "worker", "--database", url]
                    + ["--data-dir", str(d), "--log-level", "warning"],
                    cwd=REPO,
                    env={**env(), **(extra or {})},
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
            )
    return procs


def animation_scene(frames: int, width: int = 640, height: int = 360) -> dict:
    doc = json.loads((REPO / "examples" / "brass-sphere.json").read_text())
    doc["camera"].update(width=width, height=height)
    doc["frames"] = {"start": 1, "end": frames, "step": 1}
    doc["animate"] = [
        {"path": "objects[0].center", "keys": [[1, [-1.5, 0, 0]], [frames, [1.5, 0, 0]]]}
    ]
    return parse_scene(doc).model_dump(mode="json")  # what the API stores


def wait_active(store, procs, n: int) -> None:
    deadline = time.monotonic() + 120
    while len(store.workers(state="active")) < n:
        assert time.monotonic() < deadline, "workers did not start"
        assert all(p.poll() is None for p in procs), "a worker exited"
        time.sleep(0.1)
    time.sleep(0.5)


def wait_done(store, job_id: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not store.get(job_id).finished:
        assert time.monotonic() < deadline, f"job {job_id} not done in {timeout} s"
        time.sleep(0.05)


def overheads(rows) -> tuple[list[float], list[float]]:
    """Per task: claim to completion less the render; per worker: completion to its
    next claim."""
    inside = [
        (r.finished_at - r.started_at).total_seconds() - r.stats["render_seconds"] for r in rows
    ]
    gaps, by_worker = [], {}
    for r in sorted(rows, key=lambda r: r.started_at):
        last = by_worker.get(r.worker_id)
        if last is not None:
            gaps.append((r.started_at - last).total_seconds())
        by_worker[r.worker_id] = r.finished_at
    return inside, gaps


def animation(url: str, workers: int, frames: int, tmp: Path) -> dict:
    store = JobStore(url)
    procs = start_workers(url, workers, tmp)
    try:
        wait_active(store, procs, workers)
        doc = animation_scene(frames)
        job, _ = store.submit(doc, output_format="png", body_sha256=sha(doc))
        wait_done(store, job.id, timeout=60 + frames * 2)
        job = store.get(job.id)
        rows = store.db.all(sa.select(tasks_t).where(tasks_t.c.job_id == job.id))
        stored = store.db.all(sa.select(sa.func.count()).where(images_t.c.job_id == job.id))
        won = store.db.all(
            sa.select(sa.func.count()).where(
                claims_t.c.job_id == job.id, claims_t.c.outcome == "succeeded"
            )
        )[0][0]
    finally:
        stop(procs)
        store.close()
    inside, gaps = overheads(rows)
    wall = (max(r.finished_at for r in rows) - min(r.started_at for r in rows)).total_seconds()
    render = sum(r.stats["render_seconds"] for r in rows)
    files = stored[0][0] if url.startswith("postgresql") else len({r.image_key for r in rows})
    return {
        "backend": url.split(":")[0].split("+")[0],
        "workers": workers,
        "frames": frames,
        "status": job.status.value,
        "wall_s": wall,
        "frames_per_s": frames / wall,
        "render_ms_per_frame": 1e3 * render / frames,
        "in_task_overhead_ms": 1e3 * statistics.median(inside),
        "claim_gap_ms": 1e3 * statistics.median(gaps) if gaps else None,
        "lost": sum(r.status != "succeeded" for r in rows),
        "duplicated": (files - frames) + (won - frames),
    }


def big_frame(side: int, spp: int, tile_rows: int, workers: int, tiled: bool, tmp: Path) -> dict:
    url = f"sqlite:///{tmp}/big-{workers}-{int(tiled)}.db"
    store = JobStore(url)
    limits = {"BRASS_MAX_PIXEL_SAMPLES": str(side * side * spp)}
    procs = start_workers(url, workers, tmp, limits)
    try:
        wait_active(store, procs, workers)
        doc = json.loads((REPO / "examples" / "brass-sphere.json").read_text())
        doc["camera"].update(width=side, height=side)
        doc["render"]["samples_per_pixel"] = spp
        doc["output"]["format"] = "exr"
        job, _ = store.submit(
            doc, output_format="exr", body_sha256=sha(doc), tiled=tiled, tile_rows=tile_rows
        )
        wait_done(store, job.id, timeout=3600)
        job = store.get(job.id)
    finally:
        stop(procs)
        store.close()
    return {
        "side": side,
        "spp": spp,
        "workers": workers,
        "tiled": tiled,
        "status": job.status.value,
        "error": job.error,
        "wall_s": (job.finished_at - job.created_at).total_seconds(),
        "render_s": job.stats.get("render_seconds") if job.stats else None,
        "tiles": job.stats.get("tiles") if job.stats else None,
        "assemble_s": job.stats.get("assemble_seconds") if job.stats else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--postgres", default=os.environ.get("BRASS_TEST_POSTGRES_URL"))
    ap.add_argument("--side", type=int, default=16384)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--tile-rows", type=int, default=1024)
    ap.add_argument("--skip-animation", action="store_true")
    ap.add_argument("--skip-big", action="store_true")
    args = ap.parse_args()
    results: dict = {"animation": [], "big": []}
    with tempfile.TemporaryDirectory(prefix="brass-frames-bench-") as tmp:
        tmp = Path(tmp)
        runs = [] if args.skip_animation else [("sqlite", n) for n in (1, 2)]
        if args.postgres and not args.skip_animation:
            runs += [("postgresql", n) for n in (1, 2, 3)]
        for backend, n in runs:
            if backend == "sqlite":
                r = animation(f"sqlite:///{tmp}/anim-{n}.db", n, args.frames, tmp)
            else:
                schema = Schema(args.postgres)
                try:
                    r = animation(schema.url, n, args.frames, tmp)
                finally:
                    schema.drop()
            results["animation"].append(r)
            print(json.dumps(r), flush=True)
        if not args.skip_big:
            for workers, tiled in ((1, False), (1, True), (2, True)):
                r = big_frame(args.side, args.spp, args.tile_rows, workers, tiled, tmp)
                results["big"].append(r)
                print(json.dumps(r), flush=True)
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
