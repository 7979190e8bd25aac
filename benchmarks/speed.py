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
import io
import json
import math
import os
import platform
import shlex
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
from benchmarks.speed_tables import (
    fmt_s,
    head_table,
    median,
    objects_table,
    phases_table,
    plot,
    resolution_table,
    targets,
    write_docs,
)
from kernels.reference import render_reference
from kernels.render import Renderer
from kernels.scene import Scene

ROOT = Path(__file__).resolve().parent.parent
PEERS_PYTHON = ROOT / "benchmarks" / ".peers-venv" / "bin" / "python"
MITSUBA_SCRIPT = ROOT / "benchmarks" / "peers" / "mitsuba.py"
PLOT = ROOT / "docs" / "img" / "scaling.png"

COUNTS = (1, 10, 100, 1_000, 10_000, 100_000)
MPIXELS = (0.25, 0.5, 1, 2, 4, 8)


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


def _peers_line(args, use_pov: bool, use_mitsuba: bool) -> list[str]:
    missing = (
        "skipped (--no-peers)"
        if args.no_peers
        else "not installed (bash benchmarks/peers/install.sh)"
    )
    peers = [f"{povray.version()}, 2 threads" if use_pov else f"POV-Ray: {missing}"]
    if not use_mitsuba:
        peers.append(f"Mitsuba: {missing}")
    return peers


def _head_to_head_section(args, renderer, width, height, rounds, process_rounds, use_pov,
                          use_mitsuba, peers, log) -> list[HeadToHead]:  # fmt: skip
    """Run and print part 1; returns the results for the targets."""
    log("head to head")
    common = dict(rounds=rounds, process_rounds=process_rounds, use_pov=use_pov,
                  use_mitsuba=use_mitsuba, use_numpy=not args.no_numpy, images=args.images,
                  log=log)  # fmt: skip
    heads = [
        head_to_head(renderer, "brass sphere", brass_sphere(width, height), **common),
        head_to_head(renderer, "100 spheres + shadows", many_spheres(100, width, height), **common),
    ]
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
    return heads


def _scaling_section(args, renderer, width, height, use_pov, log) -> list[dict]:
    """Run and print part 2 and the plot; returns the object-scaling rows for the targets."""
    quick = args.quick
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
    return objects


def run(args) -> None:
    width, height = (480, 270) if args.quick else (1920, 1080)
    rounds = 1 if args.quick else args.runs
    process_rounds = 1 if args.quick else min(3, rounds)
    use_pov = povray.available() and not args.no_peers
    use_mitsuba = mitsuba_available() and not args.no_peers
    renderer = Renderer()
    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    t_start = time.perf_counter()

    print(f"Machine: {machine_line(renderer)}; commit {git_commit()}; load average before the "
          f"run {os.getloadavg()[0]:.1f}.")  # fmt: skip
    peers = _peers_line(args, use_pov, use_mitsuba)
    print()
    heads = _head_to_head_section(args, renderer, width, height, rounds, process_rounds,
                                  use_pov, use_mitsuba, peers, log)  # fmt: skip
    objects = _scaling_section(args, renderer, width, height, use_pov, log)
    print("### Targets")
    print()
    print("\n".join(targets(heads, objects)))
    print()
    print(f"(whole benchmark: {time.perf_counter() - t_start:.0f} s; load average after it "
          f"{os.getloadavg()[0]:.1f})")  # fmt: skip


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
