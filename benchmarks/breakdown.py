"""Where the brass sphere's time goes: the kernel taken apart, same process.

    python -m benchmarks.breakdown [--runs 15]

1. The 1920x1080 brass sphere against variants of itself that drop one
   part at a time (no objects, the sphere behind the camera, no light, a
   dull material), for the packet kernel and the plain build (one lane,
   brute force).
2. PoCL's vector ``pow`` against ``exp2(n * log2(x))`` on 16 float lanes,
   and a check of its ``double8`` ``pow`` against numpy.
Times are minima over ``--runs`` (the machine is shared; the minimum is the
least disturbed run).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import sys
import time

import numpy as np
import pyopencl as cl

from benchmarks.scenes import ROOT
from kernels.render import Renderer, scene_features
from kernels.scene import parse_scene


def variants() -> dict:
    base = json.loads((ROOT / "examples" / "brass-sphere.json").read_text())
    base["camera"].update(width=1920, height=1080)

    def v(change):
        doc = copy.deepcopy(base)
        change(doc)
        return parse_scene(doc)

    dull = {"ambient": [0.33, 0.22, 0.03], "diffuse": [0.78, 0.57, 0.11],
            "specular": [0, 0, 0], "shininess": 1}  # fmt: skip
    return {
        "no objects (ray generation + image write)": v(lambda d: d.update(objects=[])),
        "sphere behind the camera (every ray misses)": v(
            lambda d: d["objects"][0].update(center=[0, 0, 10])
        ),
        "no light (ambient only)": v(lambda d: d.update(lights=[])),
        "dull material (no specular power)": v(lambda d: d.update(materials={"brass": dull})),
        "brass sphere": v(lambda d: None),
    }


def kernel_table(renderer: Renderer, runs: int) -> None:
    print("| variant | packet kernel | plain kernel | plain ÷ packet |")
    print("|---|---|---|---|")
    for name, scene in variants().items():
        times = {}
        for packet in (True, False):
            feats = dataclasses.replace(scene_features(scene), packet=packet)
            renderer.render(scene, features=feats)
            times[packet] = min(
                renderer.render(scene, features=feats).stats["kernel_seconds"] for _ in range(runs)
            )
        print(
            f"| {name} | {times[True] * 1e3:.1f} ms | {times[False] * 1e3:.1f} ms | "
            f"{times[False] / times[True]:.1f}× |"
        )


POW_SRC = """
kernel void with_pow(global const float *x, global float *y, float n) {
    int i = get_global_id(0); float16 v = vload16(i, x), acc = 0;
    for (int r = 0; r < 8; r++) { acc += pow(v, (float16)(n)); v *= 0.999f; }
    vstore16(acc, i, y);
}
kernel void with_exp2_log2(global const float *x, global float *y, float n) {
    int i = get_global_id(0); float16 v = vload16(i, x), acc = 0;
    for (int r = 0; r < 8; r++) { acc += exp2((float16)(n) * log2(v)); v *= 0.999f; }
    vstore16(acc, i, y);
}
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
kernel void pow_double8(global const double *x, global double *y, double n) {
    int i = get_global_id(0);
    vstore8(pow(vload8(i, x), (double8)(n)), i, y);
}
"""


def pow_table(renderer: Renderer, runs: int) -> None:
    ctx, queue = renderer.context, renderer.queue
    prog = cl.Program(ctx, POW_SRC).build(options=["-w"])  # as kernels.program builds
    n_lanes = 16 * 131072
    x = np.random.default_rng(0).uniform(0, 1, n_lanes).astype(np.float32)
    mf = cl.mem_flags
    bx = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=x)
    by = cl.Buffer(ctx, mf.WRITE_ONLY, x.nbytes)
    print("| float16 lanes, 8 powers each | time | cycles per lane (2 cores, 2.6 GHz) |")
    print("|---|---|---|")
    for name in ("with_pow", "with_exp2_log2"):
        k = cl.Kernel(prog, name)
        k.set_args(bx, by, np.float32(27.8974))
        cl.enqueue_nd_range_kernel(queue, k, (n_lanes // 16,), None)
        queue.finish()
        best = float("inf")
        for _ in range(runs // 3 + 1):
            t = time.perf_counter()
            cl.enqueue_nd_range_kernel(queue, k, (n_lanes // 16,), None)
            queue.finish()
            best = min(best, time.perf_counter() - t)
        print(f"| `{name}` | {best * 1e3:.1f} ms | {best / (8 * n_lanes) * 2.6e9 * 2:.0f} |")

    # Every 7th input is 0: a zero lane is what upsets the other lanes
    xd = np.random.default_rng(0).uniform(0, 1, 8 * 4096)
    xd[::7] = 0.0
    bxd = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=xd)
    byd = cl.Buffer(ctx, mf.WRITE_ONLY, xd.nbytes)
    k = cl.Kernel(prog, "pow_double8")
    k.set_args(bxd, byd, np.float64(27.8974))
    cl.enqueue_nd_range_kernel(queue, k, (4096,), None)
    yd = np.empty_like(xd)
    cl.enqueue_copy(queue, yd, byd)
    ref = xd**27.8974
    bad = ~np.isclose(yd, ref, rtol=1e-12, atol=0)
    print()
    print(
        f"`double8` `pow(x, 27.8974)`, x uniform in (0, 1), every 7th x = 0: {bad.mean():.2%} of "
        f"{len(xd)} results wrong (e.g. x = {xd[bad][0]:.4f}: {yd[bad][0]:.3g} instead of "
        f"{ref[bad][0]:.3g})"
        if bad.any()
        else f"`double8` `pow` with zero lanes: all {len(xd)} results right on this PoCL"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=15)
    args = ap.parse_args(argv)
    renderer = Renderer()
    print(f"device: {renderer.device_name}; 1920x1080, minimum of {args.runs} runs")
    print()
    kernel_table(renderer, args.runs)
    print()
    pow_table(renderer, args.runs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
