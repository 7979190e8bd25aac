"""Brass against its peers, and how its time scales with objects and pixels.

    python -m benchmarks.speed [--quick] [--runs 5] [--docs] [--images DIR]

1. Head to head, the brass sphere and 100 spheres + shadows at 1920x1080,
   1 spp, the peers alternating with Brass in every round: Brass's kernel
   time (``stats['kernel_seconds']``, median after a warm-up) and
   ``render_seconds`` (program lookup, packing and BVH included); a whole
   ``brass render`` process (PoCL's program cache warm) and where its time
   goes; POV-Ray 3.7 (whole process and its own "Trace Time", 2 threads);
   Mitsuba 3 ``llvm_ad_rgb`` on the nearest equivalent scene (diffuse and
   roughplastic); the float64 numpy reference (once) and Brass's error
   against it.  Every peer's time is given as a ratio to its Brass
   counterpart (in-process times to the kernel, whole processes to
   ``brass render``).
2. Scaling: ``many_spheres(n)`` for n = 1 ... 100 000 at 1920x1080, and the
   two scenes at 0.25 ... 8 Mpixel (16:9), POV-Ray's tracing time beside
   Brass's; a log-log plot goes to ``docs/img/scaling.png``.
3. The issue's targets, PASS or MISS.

The peers are optional (``bash benchmarks/peers/install.sh``); a missing one
is reported and skipped.  ``--quick`` is a smoke run: small images, one
round.  ``--docs`` also writes the output into ``docs/benchmarks.md``
between ``<!-- speed:start -->`` and ``<!-- speed:end -->``.  Medians
throughout (of the rounds, or of the runs at one point).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import io
import json
import math
import os
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import redirect_stdout
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from benchmarks.peers import povray
from benchmarks.scenes import brass_sphere, many_spheres
from kernels.reference import render_reference
from kernels.render import Renderer
from kernels.scene import Scene

ROOT = Path(__file__).resolve().parent.parent
PEERS_PYTHON = ROOT / "benchmarks" / ".peers-venv" / "bin" / "python"
MITSUBA_SCRIPT = ROOT / "benchmarks" / "peers" / "mitsuba.py"
DOCS = ROOT / "docs" / "benchmarks.md"
PLOT = ROOT / "docs" / "img" / "scaling.png"
START, END = "<!-- speed:start -->", "<!-- speed:end -->"

COUNTS = (1, 10, 100, 1_000, 10_000, 100_000)
MPIXELS = (0.25, 0.5, 1, 2, 4, 8)

# Targets of the speed issue
TARGET_SPHERE_KERNEL = 0.012
TARGET_PROCESS_VS_POV = 0.25
TARGET_SPHERES_KERNEL = 0.060
TARGET_10K_VS_100 = 3.0


def median(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def fmt_s(s: float | None) -> str:
    if s is None or not math.isfinite(s):
        return "—"
    if s < 1e-3:
        return f"{s * 1e6:.0f} µs"
    if s < 1:
        return f"{s * 1e3:.1f} ms" if s < 0.1 else f"{s * 1e3:.0f} ms"
    return f"{s:.2f} s"


def fmt_ratio(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return "—"
    return f"{x:.2f}×" if x < 10 else f"{x:.0f}×"


def ratio(a, b):
    return a / b if a is not None and b else None


def size_for(mpixel: float, aspect: float = 16 / 9) -> tuple[int, int]:
    """A (width, height) of about ``mpixel`` million pixels at ``aspect``."""
    h = round(math.sqrt(mpixel * 1e6 / aspect))
    return round(h * aspect), h


def scene_file(scene: Scene, directory: str | Path, name: str) -> Path:
    path = Path(directory) / f"{name}.json"
    path.write_text(json.dumps(scene.model_dump(mode="json")))
    return path


# ---------------------------------------------------------------------------
# One measurement of each contender


def brass_process(scene_path: Path, out: Path) -> float:
    """Seconds of one whole ``brass render`` process (this interpreter, not a shim)."""
    cmd = [sys.executable, "-m", "service.cli", "render", str(scene_path), "-o", str(out)]
    t = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT)
    return time.perf_counter() - t


_PHASES = """
import time; t0 = time.perf_counter()
import json, sys
import numpy, pyopencl
t1 = time.perf_counter()
import service.cli
from kernels.image import write_image
from kernels.render import Renderer
from kernels.scene import parse_scene
t2 = time.perf_counter()
scene = parse_scene(open(sys.argv[1], 'rb').read())
t3 = time.perf_counter()
renderer = Renderer()
t4 = time.perf_counter()
result = renderer.render(scene)
t5 = time.perf_counter()
write_image(sys.argv[2], result.image)
t6 = time.perf_counter()
s = result.stats
print(json.dumps({"import numpy, pyopencl": t1 - t0, "import brass": t2 - t1,
                  "parse scene": t3 - t2, "Renderer() (context, queue)": t4 - t3,
                  "program from cache, pack, BVH": s["build_seconds"] + s["bvh_seconds"],
                  "kernel (first launch in process)": s["kernel_seconds"],
                  "write PNG": t6 - t5, "total inside Python": t6 - t0}))
"""


def brass_phases(scene_path: Path, out: Path) -> dict:
    """Where a ``brass render``-like process spends its time (the CLI's steps, timed)."""
    t = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", _PHASES, str(scene_path), str(out)],
        check=True, capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    wall = time.perf_counter() - t
    phases = json.loads(proc.stdout.strip().splitlines()[-1])
    phases["interpreter start and exit"] = wall - phases["total inside Python"]
    phases["whole process"] = wall
    return phases


def mitsuba_available() -> bool:
    return PEERS_PYTHON.exists()


def mitsuba_run(scene_path: Path, bsdf: str, runs: int, output: Path | None = None) -> dict:
    """One Mitsuba process: a first render, then ``runs`` warm ones."""
    cmd = [str(PEERS_PYTHON), str(MITSUBA_SCRIPT), str(scene_path), "--runs", str(runs),
           "--bsdf", bsdf, "--threads", "2"]  # fmt: skip
    if output is not None:
        cmd += ["-o", str(output)]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"mitsuba failed ({proc.returncode}): {proc.stderr[-1500:]}")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    result["wall_seconds"] = wall
    return result


# ---------------------------------------------------------------------------
# Head to head


@dataclass
class HeadToHead:
    name: str
    width: int
    height: int
    kernel: list = field(default_factory=list)
    render: list = field(default_factory=list)
    process: list = field(default_factory=list)
    pov_trace: list = field(default_factory=list)
    pov_wall: list = field(default_factory=list)
    mi: dict = field(default_factory=dict)  # bsdf -> {"warm": [], "first": [], "process": []}
    mi_info: dict = field(default_factory=dict)
    phases: list = field(default_factory=list)
    numpy_seconds: float | None = None
    max_error: float | None = None
    share_2_255: float | None = None
    kernel_desc: str = ""
    notes: list = field(default_factory=list)


def head_to_head(
    renderer: Renderer, name: str, scene: Scene, *, rounds: int, process_rounds: int,
    use_pov: bool, use_mitsuba: bool, use_numpy: bool, images: Path | None = None,
    log=print,
) -> HeadToHead:  # fmt: skip
    cam = scene.camera
    h = HeadToHead(name, cam.width, cam.height)
    with tempfile.TemporaryDirectory(prefix="brass-speed-") as tmp:
        path = scene_file(scene, tmp, "scene")
        out = Path(tmp, "out.png")
        # Warm-ups: program built and first launch done; PoCL's disk cache
        # filled for the processes; Dr.Jit's kernel cache filled for Mitsuba
        renderer.render(scene)
        result = renderer.render(scene)
        h.kernel_desc = result.stats["kernel"]
        brass_process(path, out)
        bsdfs = ("diffuse", "roughplastic") if use_mitsuba else ()
        for bsdf in bsdfs:
            try:
                mitsuba_run(path, bsdf, 1)
                h.mi[bsdf] = {"warm": [], "first": [], "process": [], "wall": []}
            except RuntimeError as exc:
                h.notes.append(f"Mitsuba ({bsdf}) failed: {exc}")
        for r in range(rounds):
            result = renderer.render(scene)
            h.kernel.append(result.stats["kernel_seconds"])
            h.render.append(result.stats["render_seconds"])
            if use_pov:
                pov = povray.render(scene)
                h.pov_trace.append(pov.trace_seconds)
                h.pov_wall.append(pov.wall_seconds)
            if r < process_rounds:
                h.process.append(brass_process(path, out))
            for bsdf, acc in h.mi.items():
                m = mitsuba_run(path, bsdf, 3)
                acc["warm"].append(m["median_seconds"])
                acc["first"].append(m["first_seconds"])
                acc["process"].append(m["process_seconds"])
                acc["wall"].append(m["wall_seconds"])
                h.mi_info = {k: m[k] for k in ("mitsuba", "drjit", "variant", "llvm", "threads")}
            if r < process_rounds:
                h.phases.append(brass_phases(path, out))
            log(f"  {name} round {r + 1}/{rounds}: kernel {fmt_s(h.kernel[-1])}"
                + (f", POV-Ray trace {fmt_s(h.pov_trace[-1])}" if use_pov else ""))  # fmt: skip
        if use_numpy:
            t = time.perf_counter()
            ref = render_reference(scene)
            h.numpy_seconds = time.perf_counter() - t
            err = np.abs(result.image.astype(np.float64) - ref).max(axis=2)
            h.max_error = float(err.max())
            h.share_2_255 = float((err > 2 / 255).mean())
        if images is not None:
            _save_images(images, name, scene, result.image, path, use_pov, use_mitsuba)
    return h


def _save_images(directory: Path, name: str, scene, image, path, use_pov, use_mitsuba):
    """Brass's, POV-Ray's and Mitsuba's pictures of the scene, side by side in one PNG."""
    import OpenImageIO as oiio

    from kernels.image import write_image

    directory.mkdir(parents=True, exist_ok=True)
    slug = name.replace(" ", "-").replace("+", "")
    panels = [np.clip(image, 0, 1)]
    write_image(directory / f"{slug}-brass.png", image)
    if use_pov:
        povray.render(scene, directory / f"{slug}-povray.png")
        buf = oiio.ImageBuf(str(directory / f"{slug}-povray.png"))
        panels.append(buf.get_pixels(oiio.FLOAT)[..., :3])
    if use_mitsuba:
        exr = directory / f"{slug}-mitsuba.exr"
        mitsuba_run(path, "diffuse", 0, exr)
        panels.append(np.clip(oiio.ImageBuf(str(exr)).get_pixels(oiio.FLOAT)[..., :3], 0, 1))
    step = max(1, image.shape[1] // 640)
    strip = np.concatenate([p[::step, ::step] for p in panels], axis=1)
    write_image(directory / f"{slug}-compare.png", np.ascontiguousarray(strip, dtype=np.float32))


def head_table(results: list[HeadToHead]) -> list[str]:
    cols = " | ".join(f"{h.name} | ÷ Brass" for h in results)
    lines = [f"| | {cols} |", "|---" * (1 + 2 * len(results)) + "|"]

    def row(label, values):
        cells = []
        for value, base in values:
            cells += [fmt_s(value), fmt_ratio(ratio(value, base)) if base else ""]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")

    k = [median(h.kernel) for h in results]
    p = [median(h.process) for h in results]
    row("**Brass kernel** (`kernel_seconds`)", [(x, x) for x in k])
    row("Brass `render_seconds` (program lookup, packing, BVH, kernel)",
        [(median(h.render), None) for h in results])  # fmt: skip
    row("**`brass render`** whole process (warm PoCL cache)", [(x, x) for x in p])
    if any(h.pov_trace for h in results):
        row("POV-Ray 3.7 tracing, +WT2 (÷ Brass kernel)",
            [(median(h.pov_trace), b) for h, b in zip(results, k, strict=True)])  # fmt: skip
        row("POV-Ray 3.7 whole process (÷ `brass render`)",
            [(median(h.pov_wall), b) for h, b in zip(results, p, strict=True)])  # fmt: skip
    for bsdf in ("diffuse", "roughplastic"):
        if not any(bsdf in h.mi for h in results):
            continue

        def get(h, key, bsdf=bsdf):
            return median(h.mi[bsdf][key]) if bsdf in h.mi else None

        row(f"Mitsuba 3 `llvm_ad_rgb`, {bsdf}, direct: warm render (÷ Brass kernel)",
            [(get(h, "warm"), b) for h, b in zip(results, k, strict=True)])  # fmt: skip
        if bsdf != "diffuse":
            continue
        row(f"Mitsuba 3, {bsdf}: first render in a process (÷ Brass kernel)",
            [(get(h, "first"), b) for h, b in zip(results, k, strict=True)])  # fmt: skip
        row(f"Mitsuba 3, {bsdf}: whole process (÷ `brass render`)",
            [(get(h, "wall"), b) for h, b in zip(results, p, strict=True)])  # fmt: skip
    if any(h.numpy_seconds for h in results):
        row("numpy float64 reference, once (÷ Brass kernel)",
            [(h.numpy_seconds, b) for h, b in zip(results, k, strict=True)])  # fmt: skip
        cells = []
        for h in results:
            if h.max_error is None:
                cells += ["—", ""]
            else:
                cells += [f"{h.max_error:.1e} ({h.share_2_255:.3%} > 2/255)", ""]
        lines.append("| max channel error, Brass vs numpy | " + " | ".join(cells) + " |")
    return lines


def phases_table(results: list[HeadToHead]) -> list[str]:
    with_phases = [h for h in results if h.phases]
    if not with_phases:
        return []
    keys = list(with_phases[0].phases[0])
    lines = ["| `brass render` step | " + " | ".join(h.name for h in with_phases) + " |",
             "|---" * (1 + len(with_phases)) + "|"]  # fmt: skip
    for key in keys:
        cells = [fmt_s(median([ph[key] for ph in h.phases])) for h in with_phases]
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return lines


# ---------------------------------------------------------------------------
# Scaling


def _points(renderer: Renderer, scenes: list[Scene], runs: int, use_pov: bool, log) -> list[dict]:
    """Median timings of each scene, the scenes taken round-robin.

    Each run renders every scene once, in turn, so that a burst of load from
    other processes lands on all points of a curve alike rather than bending
    it at one point.  POV-Ray traces each scene once, in the first round,
    right after Brass's render of it.
    """
    for scene in scenes:
        renderer.render(scene)  # first launch at this size / variant
    stats: list[list[dict]] = [[] for _ in scenes]
    povs: list = [None] * len(scenes)
    for r in range(runs):
        for i, scene in enumerate(scenes):
            stats[i].append(renderer.render(scene).stats)
            if use_pov and r == 0:
                povs[i] = povray.render(scene)
        log(f"  round {r + 1}/{runs}: kernel "
            + ", ".join(fmt_s(st[-1]["kernel_seconds"]) for st in stats))  # fmt: skip
    return [
        {
            "render": median([s["render_seconds"] for s in st]),
            "kernel": median([s["kernel_seconds"] for s in st]),
            "bvh": median([s["bvh_seconds"] for s in st]),
            "render_min": min(s["render_seconds"] for s in st),
            "kernel_min": min(s["kernel_seconds"] for s in st),
            "pov_trace": pov.trace_seconds if pov else None,
            "pov_setup": pov.parse_seconds + pov.bounding_seconds if pov else None,
        }
        for st, pov in zip(stats, povs, strict=True)
    ]


def scaling_objects(renderer: Renderer, counts=COUNTS, width=1920, height=1080, *, runs=3,
                    use_pov=False, log=print) -> list[dict]:  # fmt: skip
    """Time against sphere count: ``many_spheres(n)`` with shadows."""
    scenes = [many_spheres(n, width, height, shadows=True) for n in counts]
    points = _points(renderer, scenes, runs, use_pov, log)
    return [{"n": n, "width": width, "height": height, **pt}
            for n, pt in zip(counts, points, strict=True)]  # fmt: skip


def scaling_resolution(renderer: Renderer, mpixels=MPIXELS, *, runs=3, use_pov=False,
                       log=print) -> list[dict]:  # fmt: skip
    """Time against pixel count for the brass sphere and 100 spheres + shadows."""
    rows, scenes = [], []
    for label, make in (("brass sphere", brass_sphere),
                        ("100 spheres + shadows", lambda w, h: many_spheres(100, w, h))):  # fmt: skip
        for mp in mpixels:
            w, h = size_for(mp)
            rows.append({"scene": label, "mpixel": mp, "width": w, "height": h})
            scenes.append(make(w, h))
    points = _points(renderer, scenes, runs, use_pov, log)
    return [{**row, **pt} for row, pt in zip(rows, points, strict=True)]


def objects_table(rows: list[dict]) -> list[str]:
    base = rows[0]["kernel"] if rows else None
    lines = [
        "| spheres | `render_seconds` | `kernel_seconds` | kernel, minimum | `bvh_seconds` "
        "| kernel ÷ kernel(1) | POV-Ray tracing | POV-Ray parse + bounding |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['n']:,} | {fmt_s(r['render'])} | {fmt_s(r['kernel'])} | "
            f"{fmt_s(r.get('kernel_min'))} | {fmt_s(r['bvh'])} | "
            f"{fmt_ratio(ratio(r['kernel'], base))} | {fmt_s(r['pov_trace'])} | "
            f"{fmt_s(r['pov_setup'])} |"
        )
    return lines


def resolution_table(rows: list[dict]) -> list[str]:
    lines = [
        "| scene | size | Mpixel | `render_seconds` | `kernel_seconds` | kernel per Mpixel "
        "| POV-Ray tracing | POV-Ray ÷ kernel |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        mp = r["width"] * r["height"] / 1e6
        lines.append(
            f"| {r['scene']} | {r['width']}×{r['height']} | {mp:.2f} | {fmt_s(r['render'])} | "
            f"{fmt_s(r['kernel'])} | {fmt_s(r['kernel'] / mp)} | {fmt_s(r['pov_trace'])} | "
            f"{fmt_ratio(ratio(r['pov_trace'], r['kernel']))} |"
        )
    return lines


def loglog_slope(xs, ys) -> float | None:
    pts = [(x, y) for x, y in zip(xs, ys, strict=True) if x and y and x > 0 and y > 0]
    if len(pts) < 2:
        return None
    lx, ly = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(lx, ly, 1)[0])


def plot(objects: list[dict], resolution: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.8))
    n = [r["n"] for r in objects]
    for key, label, style in (("render", "Brass render_seconds", "o-"),
                              ("kernel", "Brass kernel_seconds", "s-"),
                              ("bvh", "Brass bvh_seconds", "^:"),
                              ("pov_trace", "POV-Ray 3.7 tracing", "d--")):  # fmt: skip
        ys = [r[key] for r in objects]
        if any(y for y in ys):
            a.plot(n, [y if y else np.nan for y in ys], style, label=label)
    if objects:
        k0 = objects[0]["kernel"]
        a.plot(n, [k0 * x for x in n], color="0.7", lw=1, label="linear in n (from n = 1)")
    values = [r[k] for r in objects for k in ("render", "kernel", "bvh", "pov_trace") if r[k]]
    a.set(xscale="log", yscale="log", xlabel="spheres (many_spheres, shadows)", ylabel="seconds")
    if values:
        a.set_ylim(min(values) / 2, max(values) * 3)
        a.set_title(f"Time against objects, {objects[0]['width']}×{objects[0]['height']}, 1 spp")
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=8)
    for scene, colour in (("brass sphere", "C1"), ("100 spheres + shadows", "C0")):
        rows = [r for r in resolution if r["scene"] == scene]
        if not rows:
            continue
        mp = [r["width"] * r["height"] / 1e6 for r in rows]
        b.plot(mp, [r["kernel"] for r in rows], "s-", color=colour, label=f"Brass kernel, {scene}")
        pov = [r["pov_trace"] for r in rows]
        if any(pov):
            b.plot(mp, [p if p else np.nan for p in pov], "d--", color=colour, alpha=0.6,
                   label=f"POV-Ray tracing, {scene}")  # fmt: skip
        b.plot(mp, [rows[0]["kernel"] * m / mp[0] for m in mp], color="0.7", lw=1)
    b.set(xscale="log", yscale="log", xlabel="Mpixel (16:9)", ylabel="seconds",
          title="Time against resolution, 1 spp (grey: linear)")  # fmt: skip
    if resolution:
        ticks = sorted({r["mpixel"] for r in resolution})
        b.set_xticks(ticks, [f"{t:g}" for t in ticks])
        b.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    b.grid(True, which="both", alpha=0.3)
    b.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------
# Targets


def targets(heads: list[HeadToHead], objects: list[dict]) -> list[str]:
    """PASS / MISS per target, judged on the medians and, beside, on the minima.

    On a shared machine the minimum is the run least disturbed by others; the
    median is what a user would typically see while others are busy.
    """
    by_name = {h.name: h for h in heads}
    lines = ["| target | median | | minimum | |", "|---|---|---|---|---|"]

    def check(label, med, best, limit, shown):
        cells = []
        for value in (med, best):
            verdict = "—" if value is None else ("PASS" if value <= limit else "MISS")
            cells += [shown(value) if value is not None else "—", f"**{verdict}**"]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")

    def mn(xs):
        xs = [x for x in xs if x is not None]
        return min(xs) if xs else None

    sphere = by_name.get("brass sphere")
    many = by_name.get("100 spheres + shadows")
    if sphere:
        check(f"brass sphere kernel ≤ {TARGET_SPHERE_KERNEL * 1e3:.0f} ms", median(sphere.kernel),
              mn(sphere.kernel), TARGET_SPHERE_KERNEL, fmt_s)  # fmt: skip
        med = (median(sphere.process), median(sphere.pov_wall))
        best = (mn(sphere.process), mn(sphere.pov_wall))
        shown = {ratio(*med): med, ratio(*best): best}
        check(f"brass sphere: `brass render` whole process ≤ {TARGET_PROCESS_VS_POV}× POV-Ray's",
              ratio(*med), ratio(*best), TARGET_PROCESS_VS_POV,
              lambda r: f"{r:.2f}× ({fmt_s(shown[r][0])} vs {fmt_s(shown[r][1])})")  # fmt: skip
    if many:
        check(f"100 spheres + shadows kernel ≤ {TARGET_SPHERES_KERNEL * 1e3:.0f} ms",
              median(many.kernel), mn(many.kernel), TARGET_SPHERES_KERNEL, fmt_s)  # fmt: skip
    by_n = {r["n"]: r for r in objects}
    if 100 in by_n and 10_000 in by_n:
        a, b = by_n[10_000], by_n[100]
        check(f"10 000 spheres kernel ≤ {TARGET_10K_VS_100:.0f}× 100 spheres' "
              f"({objects[0]['width']}×{objects[0]['height']})",
              ratio(a["kernel"], b["kernel"]), ratio(a.get("kernel_min"), b.get("kernel_min")),
              TARGET_10K_VS_100, lambda r: f"{r:.2f}×")  # fmt: skip
        check(f"… the same with `render_seconds` (BVH build included, ≤ {TARGET_10K_VS_100:.0f}×)",
              ratio(a["render"], b["render"]), ratio(a.get("render_min"), b.get("render_min")),
              TARGET_10K_VS_100, lambda r: f"{r:.2f}×")  # fmt: skip
    big = [r for r in objects if r["n"] >= 100]
    slope = loglog_slope([r["n"] for r in big], [r["kernel"] for r in big])
    slope_min = loglog_slope([r["n"] for r in big], [r.get("kernel_min") for r in big])
    if slope is not None:
        check("object curve sub-linear: log-log slope of the kernel time over n ≥ 100 below 1",
              slope, slope_min, 0.999, lambda x: f"slope {x:.2f}")  # fmt: skip
    return lines


# ---------------------------------------------------------------------------


def machine_line(renderer: Renderer) -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} vCPUs ({cpu}); Brass device `{renderer.device_name}`"


def git_commit() -> str:
    """HEAD's short hash (or $BRASS_BENCH_COMMIT, for a run from an exported tree)."""
    if label := os.environ.get("BRASS_BENCH_COMMIT"):
        return label
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True,
                             capture_output=True, check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "status", "--porcelain", "kernels"], cwd=ROOT, text=True,
                               capture_output=True).stdout.strip()  # fmt: skip
        return out + (" (kernels/ modified in the working tree)" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def run(args) -> None:
    quick = args.quick
    width, height = (480, 270) if quick else (1920, 1080)
    rounds = 1 if quick else args.runs
    process_rounds = 1 if quick else min(3, rounds)
    use_pov = povray.available() and not args.no_peers
    use_mitsuba = mitsuba_available() and not args.no_peers
    renderer = Renderer()
    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    t_start = time.perf_counter()

    print(f"Machine: {machine_line(renderer)}; commit {git_commit()}; load average before the "
          f"run {os.getloadavg()[0]:.1f}.")  # fmt: skip
    peers = []
    if use_pov:
        peers.append(f"{povray.version()}, 2 threads")
    else:
        peers.append("POV-Ray: " + ("skipped (--no-peers)" if args.no_peers else
                                    "not installed (bash benchmarks/peers/install.sh)"))  # fmt: skip
    if not use_mitsuba:
        peers.append("Mitsuba: " + ("skipped (--no-peers)" if args.no_peers else
                                    "not installed (bash benchmarks/peers/install.sh)"))  # fmt: skip
    print()

    log("head to head")
    heads = [
        head_to_head(renderer, "brass sphere", brass_sphere(width, height), rounds=rounds,
                     process_rounds=process_rounds, use_pov=use_pov, use_mitsuba=use_mitsuba,
                     use_numpy=not args.no_numpy, images=args.images, log=log),
        head_to_head(renderer, "100 spheres + shadows", many_spheres(100, width, height),
                     rounds=rounds, process_rounds=process_rounds, use_pov=use_pov,
                     use_mitsuba=use_mitsuba, use_numpy=not args.no_numpy, images=args.images,
                     log=log),
    ]  # fmt: skip
    for h in heads:
        if h.mi_info:
            info = h.mi_info
            peers.append(f"Mitsuba {info['mitsuba']} (Dr.Jit {info['drjit']}, "
                         f"`{info['variant']}`, {info['threads']} threads, "
                         f"LLVM {Path(info['llvm'] or '?').name})")  # fmt: skip
            break
    print(f"Peers: {'; '.join(peers)}.")
    print()
    print(f"### Head to head, {width}×{height}, 1 spp")
    print()
    print(f"Medians of {rounds} round(s); in each round Brass (in-process), POV-Ray, "
          f"a `brass render` process (first {process_rounds} rounds) and Mitsuba "
          "(one process, median of 3 warm renders) ran one after the other.")  # fmt: skip
    print()
    print("\n".join(head_table(heads)))
    for h in heads:
        spread = " / ".join(fmt_s(f(h.kernel)) for f in (min, median, max))
        print(f"\n{h.name}: kernel variant `{h.kernel_desc}`; Brass kernel min / median / max "
              f"over the rounds {spread}")  # fmt: skip
        for note in h.notes:
            print(f"- {note}")
    print()
    print(
        "Where a whole `brass render` goes (the CLI's steps timed in one process, "
        f"median of {process_rounds}):"
    )
    print()
    print("\n".join(phases_table(heads)))
    print()

    log("scaling: objects")
    counts = COUNTS[:4] if quick else COUNTS
    objects = scaling_objects(renderer, counts, width, height, runs=1 if quick else 5,
                              use_pov=use_pov, log=log)  # fmt: skip
    log("scaling: resolution")
    mpixels = (0.05, 0.1, 0.2) if quick else MPIXELS
    resolution = scaling_resolution(renderer, mpixels, runs=1 if quick else 5, use_pov=use_pov,
                                    log=log)  # fmt: skip
    runs_note = "1 run" if quick else "median of 5 runs after a warm-up"
    print(f"### Scaling with objects, {width}×{height}, 1 spp, shadows ({runs_note}, "
          "the points taken round-robin; POV-Ray once per point)")  # fmt: skip
    print()
    print("\n".join(objects_table(objects)))
    print()
    print(f"### Scaling with resolution ({runs_note}, the points taken round-robin; "
          "POV-Ray once per point)")  # fmt: skip
    print()
    print("\n".join(resolution_table(resolution)))
    print()
    plot_path = args.plot or (Path(tempfile.gettempdir()) / "brass-scaling.png" if quick else PLOT)
    plot(objects, resolution, plot_path)
    shown = plot_path.relative_to(ROOT) if plot_path.is_relative_to(ROOT) else plot_path
    print(f"![time against objects and resolution]({Path(shown).as_posix().removeprefix('docs/')})")
    print()
    print("### Targets")
    print()
    print("\n".join(targets(heads, objects)))
    print()
    print(f"(whole benchmark: {time.perf_counter() - t_start:.0f} s; load average after it "
          f"{os.getloadavg()[0]:.1f})")  # fmt: skip


PREAMBLE = """\
## Speed against peers, and scaling (speed issue)

```sh
bash benchmarks/peers/install.sh    # optional extras: POV-Ray 3.7 (Debian), Mitsuba 3 (own venv)
python -m benchmarks.speed --docs   # about 2.5 minutes; --quick for a smoke run
```

How the peers' scenes are made equivalent (details in `benchmarks/peers/povray.py` and
`benchmarks/peers/mitsuba.py`):

- **POV-Ray** renders the same scene: z negated (POV-Ray is left-handed), `angle` = the
  horizontal field of view `2 atan(tan(fov_y/2)·aspect)`, one ray per pixel centre (`-A`),
  point lights without falloff, pigment K_d with `diffuse 1`, `ambient` K_a/K_d,
  `phong` (R·V)^shininess. Two differences remain: POV-Ray's highlight takes the light's
  colour, so a coloured K_s becomes its mean (brass: white 0.91 for (0.99, 0.94, 0.81));
  and with shadows off the objects are `no_shadow` (POV-Ray's `shadowless` lights make no
  highlights). Output is linear (`File_Gamma=1.0`). Its pictures match Brass's to 1/255
  except the highlight's blue channel, pewter's coloured floor highlight and shadow edges.
- **Mitsuba 3** (`llvm_ad_rgb`, Debian's LLVM 19: Dr.Jit cannot compile with LLVM 15) is a
  physically based renderer: the nearest scene is a `diffuse` (or `roughplastic`) sphere
  under a `point` emitter with the `direct` integrator, one emitter sample, 1 spp from the
  `independent` sampler. It has no ambient term, its light falls off with 1/d², and it
  always traces a shadow ray (Brass's brass sphere has shadows off).
- **numpy** is `kernels.reference.render_reference`, float64, run once.

Ratios are the peer's time over its Brass counterpart: in-process times over the Brass
kernel (`stats['kernel_seconds']`), whole processes over a whole `brass render` process
(`python -m service.cli render`, the running interpreter, not a pyenv shim, which adds
about 1 s). `render_seconds` adds program lookup, scene packing and the BVH build to the
kernel.
"""


def write_docs(text: str, command: str) -> None:
    date = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    body = (
        f"{START}\n{PREAMBLE}\n"
        f"Command: `{command}`, run {date}.\n\n"
        "The machine is shared: other people's tests and builds ran during this run (see the\n"
        "load averages, on 2 cores), so single numbers move by ±15 % on a quiet machine and by\n"
        "up to 2× under load; the ratios within one table (each peer alternating with Brass in\n"
        "the same rounds) are what to read. The lead may rerun it after kernel tuning\n"
        "(`python -m benchmarks.speed --docs` rewrites this section).\n\n"
        f"{text.rstrip()}\n"
        f"{END}"
    )
    doc = DOCS.read_text()
    if START in doc and END in doc:
        head, rest = doc.split(START, 1)
        tail = rest.split(END, 1)[1]
        doc = head + body + tail
    else:
        doc = doc.rstrip("\n") + "\n\n" + body + "\n"
    DOCS.write_text(doc)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke run: small images, one round")
    ap.add_argument("--runs", type=int, default=7, help="rounds of the head-to-head (≥ 5)")
    ap.add_argument("--no-peers", action="store_true", help="Brass only")
    ap.add_argument("--no-numpy", action="store_true", help="skip the float64 reference")
    ap.add_argument("--images", type=Path, help="write each renderer's picture here")
    ap.add_argument("--plot", type=Path, help=f"the plot's path (default {PLOT.relative_to(ROOT)})")
    ap.add_argument("--docs", action="store_true", help="write the output into docs/benchmarks.md")
    args = ap.parse_args(argv)
    buf = io.StringIO()
    with redirect_stdout(buf):
        run(args)
    text = buf.getvalue()
    sys.stdout.write(text)
    if args.docs:
        argv_shown = sys.argv[1:] if argv is None else argv
        write_docs(text, shlex.join(["python", "-m", "benchmarks.speed", *argv_shown]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
