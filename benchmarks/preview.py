"""What the live preview costs a job, and what the preview route costs a request.

A real in-process worker (PoCL kernel, a SQLite job store and image files in a
temporary directory) renders the same job alternately with the preview off
(``preview_seconds`` past any render: the product's path for a job shorter than
``preview_seconds``), with the default (1 s: started after a second, written at most
once a second) and in its worst case (``preview_seconds=0``: started at the first
band, a new blob at every band, written with every heartbeat). Then it times
what ``GET /v1/jobs/{id}/preview`` does for the finished job: read the frame's blobs
and stack them (:func:`jobs.preview.compose`), and encode the PNG.

    python benchmarks/preview.py [--size 1920x1080] [--spp 64] [--runs 5] [--tiles]

``--tiles`` submits the job as tiles (``frame_tile_rows`` 256), where every tile writes
its preview whatever ``preview_seconds``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from jobs.images import open_image_store  # noqa: E402
from jobs.preview import compose  # noqa: E402
from jobs.store import JobStore  # noqa: E402
from jobs.worker import Worker  # noqa: E402
from kernels.png import encode_png  # noqa: E402
from kernels.render import Renderer  # noqa: E402

MODES = {"off": 1e9, "default (1 s)": 1.0, "worst case": 0.0}


def scene(width: int, height: int, spp: int) -> dict:
    doc = json.loads((REPO / "examples" / "mirrors.json").read_text())
    doc["camera"].update(width=width, height=height)
    doc.setdefault("render", {})["samples_per_pixel"] = spp
    return doc


def one_job(store, images, renderer, doc, preview_seconds: float, tiles: bool) -> dict:
    """Submit and render one job; its wall seconds, render seconds and preview bytes."""
    tiling = {"tiled": True, "tile_rows": 256} if tiles else {}
    job, _ = store.submit(doc, output_format="png", body_sha256="0" * 64, **tiling)
    worker = Worker(store, images, renderer=renderer, worker_id="bench",
                    preview_seconds=preview_seconds, error_estimate=None)  # fmt: skip
    t0 = time.perf_counter()
    while worker.run_once():
        pass
    wall = time.perf_counter() - t0
    done = store.get(job.id)
    assert done.status.value == "succeeded", done.error
    blobs = store.previews(job.id, None)
    return {
        "id": job.id,
        "wall": wall,
        "render": done.stats["render_seconds"],
        "bytes": sum(len(b) for b in blobs if b),
    }


def route_cost(store, job_id: str, width: int, height: int, runs: int = 20) -> tuple:
    """Median ms of reading the blobs and composing, and of encoding the PNG."""
    read, encode, size = [], [], 0
    for _ in range(runs):
        t0 = time.perf_counter()
        canvas, _ = compose(store.previews(job_id, None), width, height)
        t1 = time.perf_counter()
        size = len(encode_png(canvas))
        read.append(t1 - t0)
        encode.append(time.perf_counter() - t1)
    return 1e3 * statistics.median(read), 1e3 * statistics.median(encode), size, canvas.shape


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", default="1920x1080", help="WIDTHxHEIGHT (default 1920x1080)")
    parser.add_argument("--spp", type=int, default=64, help="samples per pixel (default 64)")
    parser.add_argument("--runs", type=int, default=5, help="jobs per mode (default 5)")
    parser.add_argument("--tiles", action="store_true", help="submit the job as tiles")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    doc = scene(width, height, args.spp)
    renderer = Renderer()
    results: dict[str, list[dict]] = {m: [] for m in MODES}
    with tempfile.TemporaryDirectory(prefix="brass-bench-preview-") as tmp:
        store = JobStore(f"sqlite:///{tmp}/jobs.db")
        images = open_image_store(store, Path(tmp) / "data")
        one_job(store, images, renderer, doc, 1e9, args.tiles)  # the build, not timed
        for _ in range(args.runs):  # alternate: the machine's load hits both alike
            for mode, seconds in MODES.items():
                results[mode].append(one_job(store, images, renderer, doc, seconds, args.tiles))
        shown = results["worst case"][-1]
        read_ms, encode_ms, png, shape = route_cost(store, shown["id"], width, height)
        store.close()
    base = {k: statistics.median(r[k] for r in results["off"]) for k in ("wall", "render")}
    kind = "tiles of 256 rows" if args.tiles else "one task"
    print(f"{width}x{height}, {args.spp} spp, {kind}, median of {args.runs} jobs a mode")
    print(f"{'preview':<14} {'job s':>8} {'render s':>9} {'ratio':>7} {'blob bytes':>11}")
    for mode, rows in results.items():
        wall = statistics.median(r["wall"] for r in rows)
        render = statistics.median(r["render"] for r in rows)
        size = statistics.median(r["bytes"] for r in rows)
        print(f"{mode:<14} {wall:8.3f} {render:9.3f} {wall / base['wall']:7.3f} {size:11.0f}")
    print(f"GET /preview of the finished job ({shape[1]}x{shape[0]} RGBA): read + compose "
          f"{read_ms:.1f} ms, PNG encode {encode_ms:.1f} ms, {png} bytes")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
