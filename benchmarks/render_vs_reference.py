"""Kernel on PoCL against the float64 numpy reference, same scenes, same run.

    python -m benchmarks.render_vs_reference [--width 1920 --height 1080] [--runs 5]

For each example scene, rendered at the given size: the kernel's time (median
of ``--runs`` after one warm-up, program already built), its Mrays/s, the
reference's time (one run), the ratio, and the error between the two (max
channel error, share of pixels beyond 2/255).  Then the cost of the program
build: a ``brass render`` process with an empty PoCL cache, then again.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from kernels.reference import render_reference
from kernels.render import Renderer
from kernels.scene import parse_scene

ROOT = Path(__file__).resolve().parent.parent
SCENES = ["brass-sphere.json", "spheres-floor.json"]


def scene_at(name: str, width: int, height: int):
    doc = json.loads((ROOT / "examples" / name).read_text())
    doc = copy.deepcopy(doc)
    doc["camera"]["width"], doc["camera"]["height"] = width, height
    return parse_scene(doc)


def time_kernel(renderer: Renderer, scene, runs: int):
    renderer.render(scene)  # build and first launch
    times, result = [], None
    for _ in range(runs):
        result = renderer.render(scene)
        times.append(result.stats["kernel_seconds"])
    return statistics.median(times), result


def build_cost(scene_path: Path) -> tuple[float, float]:
    """Whole-process `brass render` seconds with a cold, then a warm PoCL cache."""
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
        env = {**os.environ, "POCL_CACHE_DIR": cache}
        times = []
        for _ in range(2):
            t = time.perf_counter()
            subprocess.run(
                [sys.executable, "-m", "service.cli", "render", str(scene_path), "-o",
                 f"{out}/o.png"], check=True, env=env, capture_output=True,
            )  # fmt: skip
            times.append(time.perf_counter() - t)
    return times[0], times[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args(argv)

    renderer = Renderer()
    print(f"device: {renderer.device_name}; {args.width}x{args.height}")
    print()
    print(
        "| scene | spp | kernel | Mrays/s | numpy float64 | numpy / kernel | max error | > 2/255 |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name in SCENES:
        scene = scene_at(name, args.width, args.height)
        kernel_s, result = time_kernel(renderer, scene, args.runs)
        t = time.perf_counter()
        ref = render_reference(scene)
        ref_s = time.perf_counter() - t
        err = np.abs(result.image.astype(np.float64) - ref).max(axis=2)
        rays = result.stats["rays"]
        print(
            f"| {name} | {scene.render.samples_per_pixel} | {kernel_s * 1e3:.1f} ms | "
            f"{rays / kernel_s / 1e6:.1f} | {ref_s:.2f} s | {ref_s / kernel_s:.0f}× | "
            f"{err.max():.2e} | {(err > 2 / 255).mean():.4%} |"
        )
    print()
    cold, warm = build_cost(ROOT / "examples" / "brass-sphere.json")
    print("| `brass render examples/brass-sphere.json` (whole process) | seconds |")
    print("|---|---|")
    print(f"| empty PoCL cache (program built) | {cold:.2f} |")
    print(f"| second run (program from PoCL's cache) | {warm:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
