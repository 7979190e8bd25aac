"""Memory of the job side of the API: converting an image on demand, and importing
the modules the API process uses. Each measurement runs in a fresh interpreter.

    python3 -m benchmarks.jobs_memory convert --size 4096 [--max-pixels N]
    python3 -m benchmarks.jobs_memory imports [--compare /path/to/other/checkout] [--runs 7]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
JOB = "0123456789abcdef0123456789abcdef"

_WRITE = """
import numpy as np, sys
from jobs.images import FileImageStore
image = np.random.default_rng(1).random(({n}, {n}, 3), dtype=np.float32)
FileImageStore({data!r}).put({job!r}, 1, image, {{}})
"""

_CONVERT = """
import resource, time
import kernels.image
from jobs.images import FileImageStore
store = FileImageStore({data!r})
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
kw = {{"max_pixels": {max_pixels}}} if {max_pixels} else {{}}
t = time.perf_counter()
try:
    result = f"{{len(store.get_bytes({job!r} + '-1', 'png', **kw))}} bytes"
except Exception as exc:
    result = type(exc).__name__
seconds = time.perf_counter() - t
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(f"{n}x{n} -> png: {{result}}, {{seconds:.2f}} s, "
      f"peak RSS {{peak:.0f}} MiB (+{{peak - before:.0f}} MiB during the call)")
"""

_IMPORT = """
import resource, sys, time
t = time.perf_counter()
import {modules}
seconds = time.perf_counter() - t
heavy = [m for m in ("pyopencl", "OpenImageIO") if m in sys.modules]
print(seconds, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, ",".join(heavy) or "-")
"""

# The API's job-side imports: with the sweep in jobs.housekeeping, and (older
# checkouts) in jobs.worker.
API_MODULES = (
    "service.main",
    "jobs.store, jobs.images, jobs.housekeeping",
    "jobs.store, jobs.images, jobs.worker",
)


def convert(size: int, max_pixels: int) -> None:
    with tempfile.TemporaryDirectory(prefix="brass-convert-") as data:
        args = {"n": size, "data": data, "job": JOB, "max_pixels": max_pixels}
        subprocess.run([sys.executable, "-c", _WRITE.format(**args)], cwd=ROOT, check=True)
        subprocess.run([sys.executable, "-c", _CONVERT.format(**args)], cwd=ROOT, check=True)


def imports(checkouts: list[Path], runs: int) -> None:
    results: dict[tuple, list] = {}
    for _ in range(runs):  # interleaved, so that a busy moment hits every case alike
        for checkout in checkouts:
            for modules in API_MODULES:
                code = _IMPORT.format(modules=modules)
                out = subprocess.run(
                    [sys.executable, "-c", code], cwd=checkout, capture_output=True, text=True
                )
                if out.returncode == 0:
                    results.setdefault((checkout, modules), []).append(out.stdout.split())
    for (checkout, modules), rows in results.items():
        times = [float(r[0]) * 1000 for r in rows]
        print(
            f"{checkout}: import {modules}: min {min(times):.0f} ms, "
            f"median {statistics.median(times):.0f} ms, maxrss "
            f"{min(float(r[1]) for r in rows):.1f} MiB, loaded: {rows[0][2]}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    c = sub.add_parser("convert")
    c.add_argument("--size", type=int, default=4096)
    c.add_argument("--max-pixels", type=int, default=0, help="0: the default bound")
    i = sub.add_parser("imports")
    i.add_argument("--compare", type=Path, action="append", default=[])
    i.add_argument("--runs", type=int, default=7)
    args = parser.parse_args()
    if args.what == "convert":
        convert(args.size, args.max_pixels)
    else:
        imports([ROOT, *args.compare], args.runs)


if __name__ == "__main__":
    main()
