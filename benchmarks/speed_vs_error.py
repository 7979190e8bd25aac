"""Speed against error: every kernel variant and sample count, against the float64 reference.

    python -m benchmarks.speed_vs_error [--width 640 --height 360] [--runs 5] [--docs]

For each scene (the brass sphere, spheres-floor, and the hard case
"translated 1e4"), each variant (fp32 naive, fp32 robust, fp32 robust with
``-cl-fast-relaxed-math``, fp64 robust, and the generic unspecialised fp32
robust kernel) and each sample count (1, 4, 16, 64 spp): the kernel time
(median of ``--runs`` renders in this process after a warm-up that builds the
program), Mrays/s (camera samples per second), and the error against the
float64 reference rendered at ``--ref-spp`` (64) samples per pixel: RMSE,
max channel error and the share of pixels beyond 2/255, on display values
clamp(v, 0, 1) over all pixels (aliasing included: that is what more samples
buy).  A Pareto plot (time against RMSE, one point per variant and spp) goes
to ``docs/img/speed-vs-error.png``; ``--docs`` writes the tables and the
recommendation between ``<!-- speed_vs_error:start -->`` and
``<!-- speed_vs_error:end -->`` in ``docs/benchmarks.md``.
"""

from __future__ import annotations

import argparse
import copy
import datetime
import io
import json
import math
import statistics
import subprocess
import sys
import time
from contextlib import redirect_stdout
from pathlib import Path

import numpy as np

from benchmarks.hard_cases import CASES, LSB, case_scene
from benchmarks.hard_cases_judge import Judge, measure
from kernels.program import Features
from kernels.reference import render_reference
from kernels.render import Renderer
from kernels.scene import Scene, parse_scene

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs" / "benchmarks.md"
PLOT = ROOT / "docs" / "img" / "speed-vs-error.png"
START, END = "<!-- speed_vs_error:start -->", "<!-- speed_vs_error:end -->"
SPPS = (1, 4, 16, 64)

# name -> (precision, robust, extra build options, generic)
VARIANTS = {
    "fp32 naive": ("fp32", False, (), False),
    "fp32 robust": ("fp32", True, (), False),
    "fp32 fast-math": ("fp32", True, ("-cl-fast-relaxed-math",), False),
    "fp64": ("fp64", True, (), False),
    "fp32 generic": ("fp32", True, (), True),
}
FAST = "-cl-fast-relaxed-math"


def scene_docs(width: int, height: int) -> dict[str, dict]:
    def example(name):
        doc = json.loads((ROOT / "examples" / name).read_text())
        doc["camera"].update(width=width, height=height)
        return doc

    return {
        "brass sphere": example("brass-sphere.json"),
        "spheres-floor": example("spheres-floor.json"),
        "translated 1e4": CASES["translated 1e4"].build(width, height),
    }


def with_settings(doc: dict, spp: int, precision: str) -> Scene:
    doc = copy.deepcopy(doc)
    doc.setdefault("render", {}).update(samples_per_pixel=spp, precision=precision)
    return parse_scene(doc)


def errors(image: np.ndarray, ref: np.ndarray) -> tuple[float, float, float]:
    """RMSE, max channel error, share of pixels beyond 2/255 (display values, all pixels)."""
    shown = np.clip(np.nan_to_num(image.astype(np.float64), nan=1.0), 0, 1)
    diff = np.abs(shown - np.clip(ref, 0, 1))
    diff[~np.isfinite(image)] = 1.0
    per_pixel = diff.max(axis=2)
    return (
        float(np.sqrt((diff**2).mean())),
        float(per_pixel.max()),
        float((per_pixel > 2 * LSB).mean()),
    )


def render_kwargs(variant: str) -> dict:
    precision, robust, extra, generic = VARIANTS[variant]
    kw = {"robust": robust, "extra_options": extra}
    if generic:
        kw["features"] = Features(fp64=precision == "fp64", robust=robust)
    return kw


def time_variants(renderer: Renderer, scenes: dict[str, Scene], runs: int):
    """{variant: (median kernel seconds, last result)}, the variants taking turns each round.

    Turns rather than one variant after another, so that the shared machine's
    drifting load falls on every variant alike.
    """
    kws = {v: render_kwargs(v) for v in scenes}
    results = {v: renderer.render(scenes[v], **kws[v]) for v in scenes}  # build, first launch
    times: dict[str, list[float]] = {v: [] for v in scenes}
    for _ in range(runs):
        for v in scenes:
            results[v] = renderer.render(scenes[v], **kws[v])
            times[v].append(results[v].stats["kernel_seconds"])
    return {v: (statistics.median(times[v]), results[v]) for v in scenes}


def pareto(points: list[tuple[float, float]]) -> list[bool]:
    """Which points no other point beats in both time and error."""
    return [
        not any(t2 <= t and e2 <= e and (t2, e2) != (t, e) for t2, e2 in points) for t, e in points
    ]


def plot(rows: list[dict], scenes: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    markers = {"fp32 naive": "x", "fp32 robust": "o", "fp32 fast-math": "^", "fp64": "s",
               "fp32 generic": "D"}  # fmt: skip
    fig, axes = plt.subplots(1, len(scenes), figsize=(4.6 * len(scenes), 4.0), squeeze=False)
    for ax, scene in zip(axes[0], scenes, strict=True):
        here = [r for r in rows if r["scene"] == scene]
        front = pareto([(r["seconds"], max(r["rmse"], 1e-9)) for r in here])
        for variant, marker in markers.items():
            pts = sorted((r for r in here if r["variant"] == variant), key=lambda r: r["spp"])
            xs = [r["seconds"] * 1e3 for r in pts]
            ys = [max(r["rmse"], 1e-9) for r in pts]
            ax.plot(xs, ys, marker=marker, linestyle="-", linewidth=0.8, label=variant)
            for r, x, y in zip(pts, xs, ys, strict=True):
                ax.annotate(str(r["spp"]), (x, y), textcoords="offset points", xytext=(3, 3),
                            fontsize=6)  # fmt: skip
        for r, on in zip(here, front, strict=True):
            if on:
                ax.plot(r["seconds"] * 1e3, max(r["rmse"], 1e-9), "o", markersize=11,
                        markerfacecolor="none", markeredgecolor="black", linewidth=0.6)  # fmt: skip
        ax.set_xscale("log")
        ax.set_yscale("log")
        # Minor-tick labels crowd a panel that spans less than a decade
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_title(scene, fontsize=10)
        ax.set_xlabel("kernel time (ms, median)")
        ax.grid(True, which="both", linewidth=0.3)
    axes[0][0].set_ylabel("RMSE against float64 reference (display values)")
    axes[0][-1].legend(fontsize=7, loc="upper right")
    fig.suptitle("Speed against error (numbers: spp; rings: Pareto front)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def geomean(xs) -> float:
    xs = list(xs)
    return math.exp(sum(math.log(x) for x in xs) / len(xs))


def fast_math_on_hard_cases(renderer: Renderer) -> tuple[int, int, list[str]]:
    """(cases within the robust bounds, cases, failures) for fast-math fp32 at 64x48."""
    fails = []
    for name, case in CASES.items():
        judge = Judge.of(case_scene(name, 64, 48, judge=True))
        scene = case_scene(name, 64, 48)
        image = renderer.render(scene, extra_options=(FAST,)).image
        m = measure(image, None, judge)
        if not m.passes(case.hit_miss_bound):
            fails.append(f"{name} ({m.beyond:.2%}, NaN {m.nans})")
    return len(CASES) - len(fails), len(CASES), fails


def run(args) -> str:
    renderer = Renderer()
    docs = scene_docs(args.width, args.height)
    rows: list[dict] = []
    t_start = time.perf_counter()
    ref_seconds = {}
    print(f"device: {renderer.device_name}; {args.width}x{args.height}; "
          f"kernel time: median of {args.runs}; reference at {args.ref_spp} spp")  # fmt: skip
    for scene_name, doc in docs.items():
        t = time.perf_counter()
        ref = render_reference(with_settings(doc, args.ref_spp, "fp64"))
        ref_seconds[scene_name] = time.perf_counter() - t
        images = {}
        for spp in SPPS:
            scenes = {v: with_settings(doc, spp, VARIANTS[v][0]) for v in VARIANTS}
            for variant, (seconds, result) in time_variants(renderer, scenes, args.runs).items():
                rmse, max_err, beyond = errors(result.image, ref)
                images[variant, spp] = result.image
                row = {
                    "scene": scene_name, "variant": variant, "spp": spp, "seconds": seconds,
                    "mrays": result.stats["rays"] / seconds / 1e6, "rmse": rmse,
                    "max": max_err, "beyond": beyond, "kernel": result.stats["kernel"],
                }  # fmt: skip
                rows.append(row)
                print(f"{scene_name:15} {variant:15} spp {spp:3d} {seconds * 1e3:8.1f} ms "
                      f"{row['mrays']:7.1f} Mrays/s  RMSE {rmse:.2e}  max {max_err * 255:6.2f}"
                      f"/255  >2/255 {beyond:.3%}", flush=True)  # fmt: skip
        # Generic and specialised compute the same thing: their images must agree
        for spp in SPPS:
            diff = np.abs(images["fp32 generic", spp] - images["fp32 robust", spp]).max()
            next(
                r for r in rows
                if (r["scene"], r["variant"], r["spp"]) == (scene_name, "fp32 generic", spp)
            )["vs_special"] = float(diff)  # fmt: skip
    fm_ok, fm_n, fm_fails = fast_math_on_hard_cases(renderer)
    total = time.perf_counter() - t_start
    plot(rows, list(docs), args.plot)
    return report(args, renderer, rows, ref_seconds, (fm_ok, fm_n, fm_fails), total)


def _intro(args, renderer, scenes, ref_seconds, total) -> None:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
    ).stdout.strip()
    print("```sh")
    print(f"python -m benchmarks.speed_vs_error --width {args.width} --height {args.height} "
          f"--runs {args.runs} --docs")  # fmt: skip
    print("```")
    print()
    print(f"Run {datetime.date.today()}, commit `{commit}`, device "
          f"`{renderer.device_name}`, {args.width}×{args.height}, whole run {total:.0f} s. "
          f"Time: `stats['kernel_seconds']`, median of {args.runs} renders in one process "
          "after a warm-up render that builds the program. Mrays/s: camera samples per "
          "second (shadow and mirror rays not counted). Error: against "
          f"`render_reference` at {args.ref_spp} spp (float64), on display values "
          "clamp(v, 0, 1), over all pixels, so it includes the aliasing that fewer "
          "samples leave. *generic* is `Features()` (every object kind compiled in, "
          "shadows, depth and spp as kernel arguments), robust fp32; the others are "
          "specialised to the scene. The reference took "
          + ", ".join(f"{ref_seconds[s]:.0f} s ({s})" for s in scenes) + ".")  # fmt: skip
    print()


def _results_table(rows, scenes) -> None:
    print("| scene | variant | spp | time (ms) | Mrays/s | RMSE | max (1/255) | > 2/255 |")
    print("|---|---|---|---|---|---|---|---|")
    order = {v: i for i, v in enumerate(VARIANTS)}
    for r in sorted(rows, key=lambda r: (scenes.index(r["scene"]), order[r["variant"]], r["spp"])):
        print(f"| {r['scene']} | {r['variant']} | {r['spp']} | {r['seconds'] * 1e3:.1f} | "
              f"{r['mrays']:.1f} | {r['rmse']:.2e} | {r['max'] * 255:.2f} | "
              f"{r['beyond']:.3%} |")  # fmt: skip
    print()
    print(f"![speed against error]({PLOT.relative_to(DOCS.parent).as_posix()})")
    print()


def _ratio_table(ratio, pick, scenes) -> None:
    print("Time relative to fp32 robust (geometric mean over the scenes and sample counts; "
          "per scene at 16 spp in the other columns):")  # fmt: skip
    print()
    print("| variant | time / fp32 robust | " + " | ".join(scenes) + " |")
    print("|---|---|" + "---|" * len(scenes))
    for variant in VARIANTS:
        if variant == "fp32 robust":
            continue
        per = [pick(s, variant, 16)["seconds"] / pick(s, "fp32 robust", 16)["seconds"]
               for s in scenes]  # fmt: skip
        print(f"| {variant} | {ratio(variant):.2f} | "
              + " | ".join(f"{x:.2f}" for x in per) + " |")  # fmt: skip
    print()


def _pareto_front(rows, pick, scenes) -> dict:
    """{spp: variants on the front}, after printing the note on it."""
    front = {}
    for s in scenes:
        here = [r for r in rows if r["scene"] == s]
        for r, on in zip(here, pareto([(r["seconds"], r["rmse"]) for r in here]), strict=True):
            if on:
                front.setdefault(r["spp"], set()).add(r["variant"])
    spread = max(
        max(x) / min(x) - 1
        for s in scenes
        for k in SPPS[:-1]
        for x in [[pick(s, v, k)["rmse"] for v in VARIANTS if v != "fp32 naive"]]
    )
    print(f"**Pareto front** (rings in the plot). Below {max(SPPS)} spp the robust "
          f"variants' RMSEs agree to within {spread:.1%} at each sample count (aliasing "
          "dominates), so which of them lies on the front at a given spp is decided by "
          "time alone, within the noise; the front steps from one sample count to the "
          "next, and at the reference's own sample count the arithmetic separates fp64 "
          "from fp32.")  # fmt: skip
    print()
    return front


def report(args, renderer, rows, ref_seconds, fast_math, total) -> str:
    def pick(scene, variant, spp):
        return next(
            r for r in rows if (r["scene"], r["variant"], r["spp"]) == (scene, variant, spp)
        )

    # Ratios against fp32 robust, geometric mean over scenes and spp
    def ratio(variant):
        return geomean(
            pick(s, variant, k)["seconds"] / pick(s, "fp32 robust", k)["seconds"]
            for s in scenes
            for k in SPPS
        )

    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    out = io.StringIO()
    with redirect_stdout(out):
        _intro(args, renderer, scenes, ref_seconds, total)
        _results_table(rows, scenes)
        _ratio_table(ratio, pick, scenes)
        worst = max(r.get("vs_special", 0.0) for r in rows)
        print("**Specialised against generic.** Both kernels give the same image (largest "
              f"difference between them over every scene and spp: {worst:.1e}); the generic "
              f"one takes {ratio('fp32 generic'):.2f}× the specialised one's time.")  # fmt: skip
        print()
        front = _pareto_front(rows, pick, scenes)
        print(recommendation(ratio, pick, scenes, front, fast_math, args.ref_spp))
    return out.getvalue()


def _spread(pick, scenes, variant) -> str:
    xs = [pick(s, variant, k)["seconds"] / pick(s, "fp32 robust", k)["seconds"]
          for s in scenes for k in SPPS]  # fmt: skip
    return f"{min(xs):.2f}–{max(xs):.2f} over the {len(xs)} points"


def _fp64_line(ratio, pick, scenes, ref_spp) -> str:
    fp64 = ratio("fp64")
    r1 = [pick(s, "fp64", 1)["rmse"] / pick(s, "fp32 robust", 1)["rmse"] for s in scenes]
    top = max(SPPS)
    r64 = [(pick(s, "fp32 robust", top)["rmse"], pick(s, "fp64", top)["rmse"]) for s in scenes]
    return (
        f"- *fp32 by default, fp64 on request.* fp64 takes {fp64:.2f}× the time "
        f"({_spread(pick, scenes, 'fp64')}). At 1 spp its RMSE is "
        + ", ".join(f"{x:.3f}×" for x in r1)
        + " fp32's ("
        + ", ".join(scenes)
        + "): aliasing, not arithmetic, is the error there. At "
        + (
            f"the reference's own {top} spp, where the sampling error vanishes, "
            if top == ref_spp
            else f"{top} spp "
        )  # fmt: skip
        + "the arithmetic shows: RMSE "
        + ", ".join(f"{a:.1e} (fp32) against {b:.1e} (fp64)" for a, b in r64)
        + ", all far below 1/255. With robust fp32 within bounds on every hard case, fp64 "
        "stays the scene's `render.precision` option for inputs float32 cannot hold."
    )


def recommendation(ratio, pick, scenes, front, fast_math, ref_spp) -> str:
    fm_ok, fm_n, fm_fails = fast_math
    fast, naive = ratio("fp32 fast-math"), ratio("fp32 naive")

    def spread(variant):
        return _spread(pick, scenes, variant)

    lines = ["**Defaults, from these numbers.**", ""]
    t = "translated 1e4"
    nv, rb = pick(t, "fp32 naive", 64), pick(t, "fp32 robust", 64)
    lines.append(
        f"- *Robust, not naive.* The naive kernel takes {naive:.2f}× the robust one's time "
        f"({spread('fp32 naive')}), but on *{t}* it leaves {nv['beyond']:.1%} of the pixels "
        f"beyond 2/255 at 64 spp (RMSE {nv['rmse']:.1e}) against {rb['beyond']:.2%} "
        f"(RMSE {rb['rmse']:.1e}), and the hard-case tests assert that it fails on "
        f"{sum(1 for c in CASES.values() if c.naive_fails)} of the {len(CASES)} cases "
        "(docs/accuracy.md). The naive form stays a build variant, for that comparison only."
    )
    fm = (
        f"It is within the robust bounds on {fm_ok} of {fm_n} hard cases (64×48 here; "
        "docs/accuracy.md at 128×96; tests/kernels/test_hard_cases.py in CI)"
        + (f", not on: {', '.join(fm_fails)}" if fm_fails else "")
    )
    lines.append(
        f"- *-cl-fast-relaxed-math off by default.* It takes {fast:.2f}× the robust build's "
        f"time ({spread('fp32 fast-math')}). {fm}. It stays off because the gain is "
        "small and what it buys is the compiler's licence to reorder and contract "
        "arithmetic and to assume no NaN or infinity: the kernel's robustness rests on "
        "exact orderings (the stable root, the snap onto a plane, the ulp offset), so a "
        "compiler update could break it with no change of ours. If a later kernel gains "
        "more from it, switch it on; the hard-case tests of fast-math then guard it."
    )
    lines.append(_fp64_line(ratio, pick, scenes, ref_spp))
    a, b, c = (pick("spheres-floor", "fp32 robust", k) for k in (1, 4, 16))
    lines.append(
        "- *Samples are the scene's choice (`samples_per_pixel`, default 1)*, and they are "
        "the lever for image quality: on spheres-floor 1 → 4 spp cuts RMSE from "
        f"{a['rmse']:.1e} to {b['rmse']:.1e} for {b['seconds'] / a['seconds']:.1f}× the "
        f"time, 16 spp to {c['rmse']:.1e} for {c['seconds'] / a['seconds']:.1f}×."
    )
    generic = ratio("fp32 generic")
    lines.append(
        f"- *Specialised kernels stay the default.* The generic kernel takes {generic:.2f}× "
        f"their time ({spread('fp32 generic')}) for the same image"
        + (
            "; specialising costs one program build per kind of scene (cached)."
            if generic >= 1
            else "; here the specialisation does not pay: it costs a build per kind of scene "
            "and gains nothing measurable."
        )  # fmt: skip
    )
    return "\n".join(lines)


def write_docs(text: str) -> None:
    doc = DOCS.read_text()
    block = f"{START}\n{text.rstrip()}\n{END}"
    if START in doc and END in doc:
        head, rest = doc.split(START, 1)
        _, tail = rest.split(END, 1)
        doc = head + block + tail
    else:
        doc = doc.rstrip() + "\n\n## Speed against error (robust arithmetic issue)\n\n" + block
        doc += "\n"
    DOCS.write_text(doc)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--ref-spp", type=int, default=64)
    ap.add_argument("--plot", type=Path, default=PLOT)
    ap.add_argument("--docs", action="store_true", help="write into docs/benchmarks.md")
    args = ap.parse_args(argv)
    text = run(args)
    print()
    print(text)
    if args.docs:
        write_docs(text)
        print(f"wrote {DOCS} and {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
