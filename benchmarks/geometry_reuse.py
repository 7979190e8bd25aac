"""A large asset through a real ``brass serve`` (SQLite, one worker): what reuse saves.

Uploads an icosphere of ``--subdivisions`` (8: 1 310 720 triangles) as a PLY
asset (not timed), renders a small warm-up scene with the same kernel variant
(a 320-face asset), then times POST → ``succeeded`` (polled every 20 ms) and
prints the job's stats for:

1. the first job of the asset (cold host cache: the file is parsed, the BVH built);
2. the same job again on the same worker (the shape from device memory);
3. after a restart of the server (a new worker process, the same data dir): the
   first job (the shape from the host cache) and 4. its repeat.

    python benchmarks/geometry_reuse.py [--subdivisions 8] [--size 1920x1080]
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import os
import sys
import tempfile
import time
from pathlib import Path

import httpx
import trimesh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.serving import clean_env, serving  # noqa: E402


def scene(asset: str, width: int, height: int) -> dict:
    return {
        "version": 1,
        "camera": {"position": [0, 0, 5], "look_at": [0, 0, 0], "fov_y": 40,
                   "width": width, "height": height},
        "lights": [{"type": "point", "position": [3, 3, 8]}],
        "objects": [{"type": "mesh", "asset": asset, "material": "brass",
                     "transform": [[1, 0, 0, 0.5], [0, 2, 0, 0], [0, 0, 1, 0]]}],
        "render": {"shadows": True},
    }  # fmt: skip


def upload(url: str, data: bytes) -> str:
    r = httpx.post(f"{url}/v1/assets", content=data, headers={"content-type": "model/ply"},
                   timeout=600)  # fmt: skip
    r.raise_for_status()
    assert r.json()["id"] == "sha256:" + hashlib.sha256(data).hexdigest()
    return r.json()["id"]


def run_job(url: str, doc: dict) -> tuple[float, dict]:
    """(seconds from POST to succeeded, the job's stats)."""
    t0 = time.perf_counter()
    r = httpx.post(f"{url}/v1/jobs", json=doc, timeout=60)
    r.raise_for_status()
    job_id = r.json()["id"]
    while True:
        job = httpx.get(f"{url}/v1/jobs/{job_id}", timeout=60).json()
        if job["status"] in ("succeeded", "failed", "cancelled"):
            break
        time.sleep(0.02)
    took = time.perf_counter() - t0
    if job["status"] != "succeeded":
        raise SystemExit(f"job {job_id} {job['status']}: {job.get('error')}")
    return took, job["stats"]


@contextlib.contextmanager
def server(data: Path):
    """``brass serve`` with one worker on ``data`` (SQLite); yields its URL."""
    env = clean_env(BRASS_BODY_TIMEOUT_SECONDS=600)
    with serving(data, workers=1, env=env, stop_timeout=60) as running:
        yield running.url


def report(name: str, took: float, stats: dict) -> None:
    geo = ", ".join(f"{g['source']} {g['seconds']:.3f} s" for g in stats.get("geometry", []))
    ratio = stats["render_seconds"] / stats["kernel_seconds"]
    print(f"{name:34s} POST→succeeded {took:6.2f} s  render {stats['render_seconds']:6.3f} s  "
          f"kernel {stats['kernel_seconds']:6.3f} s  ratio {ratio:5.2f}  "
          f"bvh {stats['bvh_seconds']:6.3f} s  build {stats['build_seconds']:6.3f} s  "
          f"geometry: {geo}  load {os.getloadavg()[0]:.2f}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subdivisions", type=int, default=8)
    parser.add_argument("--size", default="1920x1080")
    args = parser.parse_args()
    width, height = (int(x) for x in args.size.split("x"))
    big = trimesh.creation.icosphere(subdivisions=args.subdivisions).export(file_type="ply")
    small = trimesh.creation.icosphere(subdivisions=2).export(file_type="ply")
    with tempfile.TemporaryDirectory(prefix="brass-geometry-bench-") as tmp:
        data = Path(tmp) / "data"
        with server(data) as url:
            asset, warm = upload(url, big), upload(url, small)
            print(f"{args.subdivisions} subdivisions, {args.size}")
            run_job(url, scene(warm, width, height))  # the worker is up, its program built
            report("1. first job, cold host cache", *run_job(url, scene(asset, width, height)))
            report("2. repeat, same worker", *run_job(url, scene(asset, width, height)))
        with server(data) as url:
            run_job(url, scene(warm, width, height))
            report("3. new worker, warm host cache", *run_job(url, scene(asset, width, height)))
            report("4. repeat, same worker", *run_job(url, scene(asset, width, height)))


if __name__ == "__main__":
    main()
