"""``brass render`` of the 1080p seed against POV-Ray's, whole process, alternating.

    python -m benchmarks.latency_cli [--runs 15] [--quick] [--baseline DIR]

The seed is ``examples/brass-sphere.json`` at 1920×1080, 1 spp, written to PNG.
Each round runs one ``brass render`` process (this interpreter, ``-m service``, as
the ``brass`` script does, ``-q``, no ``BRASS_*`` variable) and one ``povray``
process of the same scene (:mod:`benchmarks.peers.povray`, 2 threads, its PNG
written), one after the other, after a warm-up of each (PoCL's program cache
filled). Times are wall clock around each process: median and 95th percentile.
``--baseline DIR`` adds a third process to each round: ``brass render`` from
another checkout (``git archive COMMIT | tar -x -C DIR``), for a before and after.

Then the breakdown: the same command in a process whose steps are timed
(:data:`_PHASES`: the modules ``brass render`` loads are imported first, group by
group, then ``service.cli.run`` runs with the renderer's, quantiser's, encoder's
and writer's functions wrapped in timers), median of ``--breakdown-runs``. Printed
as markdown (:func:`run` returns it); the target is ``brass render`` ≤ 0.25×
POV-Ray's whole process.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.peers import povray
from benchmarks.scenes import ROOT, brass_sphere

TARGET = 0.25

# One brass render in a process whose steps are timed. Module times are taken by
# importing in the order brass render loads them; the patched functions are the ones
# the CLI looks up at call time (module attributes), so the work done is the same.
_PHASES = r"""
import time
t = {"start": time.monotonic()}
import sys, json
import numpy, pyopencl
t["numpy, pyopencl"] = time.monotonic()
import pydantic, kernels.scene
t["pydantic, scene model"] = time.monotonic()
import service.cli, service.cli.local, brass.scene, kernels.render, kernels.image, kernels.png
import kernels.files
t["the CLI, renderer, image modules"] = time.monotonic()
spent = {}

def timed(module, name, key):
    inner = getattr(module, name)
    def wrapper(*a, **k):
        t0 = time.monotonic()
        try:
            return inner(*a, **k)
        finally:
            spent[key] = spent.get(key, 0.0) + time.monotonic() - t0
    setattr(module, name, wrapper)

timed(brass.scene, "load_scene", "parse")
timed(kernels.render.Renderer, "__init__", "context")
timed(kernels.render, "build_program", "program")
timed(kernels.image, "quantize", "quantize")
timed(kernels.png, "encode_png", "encode")
timed(kernels.image, "atomic_write", "write")
import kernels.error_budget
check_error = kernels.error_budget.check_error
def timed_estimate(*a, **k):
    # The estimate's own program (the fp64 pixel-list variant) is its step, not "program".
    p0, t0 = spent.get("program", 0.0), time.monotonic()
    try:
        return check_error(*a, **k)
    finally:
        spent["estimate"] = spent.get("estimate", 0.0) + time.monotonic() - t0
        spent["program"] = p0
kernels.error_budget.check_error = timed_estimate
stats = {}
render = kernels.render.Renderer.render
def keep_stats(self, *a, **k):
    result = render(self, *a, **k)
    stats.update(result.stats)
    return result
kernels.render.Renderer.render = keep_stats
main = service.cli.main
def timed_main(*a):
    t["main starts"] = time.monotonic()
    code = main(*a)
    t["main ends"] = time.monotonic()
    with open(REPORT, "w") as f:
        json.dump({"t": t, "spent": spent, "stats": stats}, f)
    return code
service.cli.main = timed_main
sys.argv = ["brass", *ARGS]
service.cli.run()
"""


def clean_env(root: Path = ROOT) -> dict[str, str]:
    """This environment without ``BRASS_*`` (a user's plain ``brass render``)."""
    env = {k: v for k, v in os.environ.items() if not k.upper().startswith("BRASS_")}
    return {**env, "PYTHONPATH": str(root)}


def brass_process(scene_path: Path, out: Path, root: Path = ROOT) -> float:
    """Seconds of one whole ``brass render`` process of the checkout at ``root``."""
    cmd = [sys.executable, "-m", "service", "render", str(scene_path), "-o", str(out), "-q"]
    t = time.monotonic()
    subprocess.run(cmd, check=True, capture_output=True, cwd=root, env=clean_env(root))
    return time.monotonic() - t


def brass_phases(scene_path: Path, out: Path, report: Path) -> dict[str, float]:
    """One timed ``brass render`` process: seconds per step (see :data:`_PHASES`)."""
    args = ["render", str(scene_path), "-o", str(out), "-q"]
    code = f"REPORT = {str(report)!r}\nARGS = {args!r}\n" + _PHASES
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, cwd=ROOT,
                   env=clean_env())  # fmt: skip
    t_end = time.monotonic()
    r = json.loads(report.read_text())
    t, spent, stats = r["t"], r["spent"], r["stats"]
    quantize, encode = spent["quantize"], spent["encode"]
    steps = {
        "interpreter start (to the first line)": t["start"] - t0,
        "import numpy, pyopencl": t["numpy, pyopencl"] - t["start"],
        "import pydantic, the scene model": t["pydantic, scene model"] - t["numpy, pyopencl"],
        "import the CLI, renderer and PNG modules": t["the CLI, renderer, image modules"]
        - t["pydantic, scene model"],
        "parse the scene": spent["parse"],
        "OpenCL platform, device, context, queue": spent["context"],
        "program (PoCL's cache)": spent["program"],
        "pack, BVH": stats["render_seconds"] - stats["kernel_seconds"] - spent["program"],
        "arguments, kernel (first launch in the process), read-back": stats["kernel_seconds"],
        "error estimate (fp64 sample, its program)": spent.get("estimate", 0.0),
        "quantise": quantize,
        "PNG encode (zlib)": encode,
        "write, fsync, rename": spent["write"] - quantize - encode,
    }
    accounted = sum(v for k, v in steps.items() if not k.startswith(("interpreter", "import")))
    steps["the rest of main (arguments, output)"] = t["main ends"] - t["main starts"] - accounted
    steps["exit"] = t_end - t["main ends"]
    steps["whole process"] = t_end - t0
    return steps


def _fmt(seconds: float) -> str:
    return f"{seconds * 1e3:.0f} ms" if seconds >= 0.01 else f"{seconds * 1e3:.1f} ms"


def p95(values: list[float]) -> float:
    return statistics.quantiles(values, n=20, method="inclusive")[-1]


def run(quick: bool = False, runs: int | None = None, breakdown_runs: int | None = None,
        log=print, baseline: Path | None = None) -> str:  # fmt: skip
    """The benchmark as a markdown section (also logged as it goes)."""
    runs = runs or (5 if quick else 15)
    breakdown_runs = breakdown_runs or (3 if quick else 5)
    scene = brass_sphere()
    load_before = os.getloadavg()[0]
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="brass-latency-cli-") as tmp:
        scene_path = Path(tmp, "seed.json")
        scene_path.write_text(json.dumps(scene.model_dump(mode="json")))
        out = Path(tmp, "out.png")
        brass_process(scene_path, out)  # warm-ups: PoCL's cache filled
        povray.render(scene)
        if baseline is not None:
            brass_process(scene_path, out, baseline)
        brass, pov, before = [], [], []
        for i in range(runs):
            brass.append(brass_process(scene_path, out))
            pov.append(povray.render(scene).wall_seconds)
            if baseline is not None:
                before.append(brass_process(scene_path, out, baseline))
            log(f"round {i + 1}/{runs}: brass render {_fmt(brass[-1])}, povray {_fmt(pov[-1])}"
                + (f", baseline {_fmt(before[-1])}" if before else ""))  # fmt: skip
        phases = [brass_phases(scene_path, out, Path(tmp, "report.json"))
                  for _ in range(breakdown_runs)]  # fmt: skip
    load_after = os.getloadavg()[0]
    seconds = time.monotonic() - started
    return _report(brass, pov, before, phases, (load_before, load_after, seconds), baseline)


def _report(brass, pov, before, phases, when, baseline) -> str:
    load_before, load_after, seconds = when
    med_b, med_p = statistics.median(brass), statistics.median(pov)
    ratio = med_b / med_p
    verdict = "PASS" if ratio <= TARGET else "MISS"
    third = f", then `brass render` of {baseline}" if before else ""
    lines = [
        f"{len(brass)} rounds, each a `brass render` process then a `povray` process{third}; "
        f"load average {load_before:.1f} before, {load_after:.1f} after; "
        f"{povray.version()}, 2 threads; whole run {seconds:.0f} s.",
        "",
        "| whole process, 1920×1080 seed to PNG | median | p95 | min | ÷ POV-Ray (medians) |",
        "|---|---|---|---|---|",
        f"| `brass render` | {_fmt(med_b)} | {_fmt(p95(brass))} | {_fmt(min(brass))} | "
        f"{ratio:.2f}× |",
    ]
    if before:
        med_o = statistics.median(before)
        lines.append(f"| `brass render`, baseline | {_fmt(med_o)} | {_fmt(p95(before))} | "
                     f"{_fmt(min(before))} | {med_o / med_p:.2f}× |")  # fmt: skip
    lines += [
        f"| `povray` | {_fmt(med_p)} | {_fmt(p95(pov))} | {_fmt(min(pov))} | 1.00× |",
        "",
        f"Target `brass render` ≤ {TARGET}× POV-Ray's whole process: **{verdict}** ({ratio:.2f}×).",
        "",
        f"Where a `brass render` process goes (median of {len(phases)} timed processes):",
        "",
        "| step | time | share |",
        "|---|---|---|",
    ]
    whole = statistics.median(p["whole process"] for p in phases)
    for step in phases[0]:
        value = statistics.median(p[step] for p in phases)
        share = "" if step == "whole process" else f"{100 * value / whole:.0f} %"
        lines.append(f"| {step} | {_fmt(value)} | {share} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="5 rounds, 3 timed processes")
    ap.add_argument("--runs", type=int, help="rounds (default 15)")
    ap.add_argument("--breakdown-runs", type=int, help="timed processes (default 5)")
    ap.add_argument("--baseline", type=Path, help="also time brass render of this checkout")
    args = ap.parse_args(argv)
    if not povray.available():
        print("povray is not installed (bash benchmarks/peers/install.sh)", file=sys.stderr)
        return 1
    log = functools.partial(print, file=sys.stderr)
    print(run(args.quick, args.runs, args.breakdown_runs, log, args.baseline))
    return 0


if __name__ == "__main__":
    sys.exit(main())
