"""The hard cases in every kernel variant against the float64 reference -> docs/accuracy.md.

    python -m benchmarks.accuracy_report [--width 128 --height 96] [--out docs/accuracy.md]

Renders each case of :mod:`benchmarks.hard_cases` in naive fp32, robust fp32,
robust fp64, fp32 with ``-cl-fast-relaxed-math`` and the plain one-pixel
kernel, measures them against :func:`kernels.reference.render_reference`, and
writes the table into ``docs/accuracy.md`` with small pictures of the naive
variant's failures under ``docs/img/``.
"""

from __future__ import annotations

import argparse
import datetime
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.hard_cases import BEYOND_BOUND, CASES, LSB, case_scene
from benchmarks.hard_cases_judge import Judge, measure, render_variant
from kernels.image import write_image
from kernels.render import Renderer

ROOT = Path(__file__).resolve().parent.parent
SHOWN = ["naive fp32", "robust fp32", "robust fp64", "fast-math fp32", "plain fp32"]
# One picture per kind of failure (the worse of each pair), to keep docs/img small
PICTURED = [
    "far sphere 1e4",
    "planet 1e5",
    "translated 1e4",
    "telephoto 1e4",
    "grazing plane",
    "inside sphere",
    "shininess 1e6",
    "coincident 1e4",
    "thin triangles 1e5",
]


def error_map(image: np.ndarray, judge: Judge) -> np.ndarray:
    """Red: channel error on display values, full red at 16/255; dim blue: excluded pixels."""
    shown = np.clip(np.nan_to_num(image.astype(np.float64), nan=1.0), 0, 1)
    err = np.abs(shown - np.clip(judge.image, 0, 1)).max(axis=2)
    err[~np.isfinite(image).all(axis=2)] = 1.0
    out = np.zeros(image.shape, np.float32)
    out[..., 0] = np.clip(err / (16 * LSB), 0, 1)
    out[judge.excluded, 2] = 0.25
    return out


def picture(path: Path, judge: Judge, images: dict[str, np.ndarray]) -> None:
    """reference | naive fp32 | robust fp32 | naive's error | robust's error, side by side."""
    naive, robust = images["naive fp32"], images["robust fp32"]

    def show(a):
        return np.clip(np.nan_to_num(a, nan=1.0, posinf=1.0, neginf=0.0), 0, 1)

    panels = [show(judge.image), show(naive), show(robust)]
    panels += [error_map(naive, judge), error_map(robust, judge)]
    sep = np.ones((judge.image.shape[0], 2, 3))
    strip = np.concatenate([x for p in panels for x in (p, sep)][:-1], axis=1)
    write_image(path, strip.astype(np.float32))


def md(text: str) -> str:
    """Text for a Markdown table cell."""
    return text.replace("|", "\\|")


def cell(m) -> str:
    hm = "—" if np.isnan(m.hit_miss) else f"{m.hit_miss:.2%}"
    return f"{hm} · {m.beyond:.2%} · {m.max_err * 255:.2f} · {m.nans}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "accuracy.md")
    args = ap.parse_args(argv)
    img_dir = args.out.parent / "img"
    img_dir.mkdir(parents=True, exist_ok=True)

    renderer = Renderer()
    t0 = time.perf_counter()
    rows, pictures, fails = run_cases(renderer, args.width, args.height, img_dir)
    seconds = time.perf_counter() - t0

    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
    ).stdout.strip()
    run = (
        f"{args.width}×{args.height}, {datetime.date.today()}, commit `{commit}`, "
        f"device `{renderer.device_name}`, {seconds:.0f} s"
    )
    lines = intro_lines(run) + result_lines(rows, fails) + picture_lines(rows, pictures)
    lines += [KERNEL_FINDINGS]
    args.out.write_text("\n".join(lines))
    print(f"wrote {args.out} and {len(pictures)} pictures in {img_dir} ({seconds:.0f} s)")
    return 0


def run_cases(renderer: Renderer, width: int, height: int, img_dir: Path):
    """Render and measure every hard case in every variant, printing a line a case and
    picturing the naive variant's failures in ``img_dir``.

    Returns (rows, pictures, fails): rows ``(name, case, judge, metrics by variant)``;
    pictures ``(name, case, file, naive metrics)``; fails ``(name, variant)`` where a
    variant held to the robust bounds misses them."""
    rows, pictures, fails = [], [], []
    for name, case in CASES.items():
        judge = Judge.of(case_scene(name, width, height, judge=True))
        metrics, images = {}, {}
        for variant in SHOWN:
            _, result, hits = render_variant(renderer, case, variant, width, height)
            metrics[variant] = measure(result.image, hits, judge)
            images[variant] = result.image
        for variant in ("robust fp32", "fast-math fp32", "plain fp32"):
            if not metrics[variant].passes(case.hit_miss_bound):
                fails.append((name, variant))
        naive = metrics["naive fp32"]
        if name in PICTURED and not naive.passes(case.hit_miss_bound):
            file = f"hard-{name.replace(' ', '-')}.png"
            picture(img_dir / file, judge, images)
            pictures.append((name, case, file, naive))
        rows.append((name, case, judge, metrics))
        print(f"{name:22} " + " | ".join(f"{v}: {cell(metrics[v])}" for v in SHOWN), flush=True)
    return rows, pictures, fails


def intro_lines(run: str) -> list[str]:
    """The page's title, how it was made (``run``: size, date, commit, device, time),
    the metrics and the bounds."""
    return [
        "# Accuracy on the hard cases",
        "",
        "Generated by `python -m benchmarks.accuracy_report` "
        f"({run}). The scenes are defined once in "
        "`benchmarks/hard_cases.py`; `tests/kernels/test_hard_cases.py` runs the same cases "
        "at 64×48 in CI and asserts the bounds below.",
        "",
        "## Metrics and bounds",
        "",
        "Every image is compared with `kernels.reference.render_reference` (numpy, float64) "
        "on display values `clamp(v, 0, 1)`, the values an 8-bit image stores.",
        "",
        "- **hit/miss**: share of *all* pixels whose pixel-centre ray hits a surface in one "
        "image and nothing in the other (`Renderer.primary_hits` against "
        "`kernels.reference.primary_hits`; not measured for fast-math, whose build "
        "`primary_hits` does not take).",
        "- **>2/255**: share of the *counted* pixels with a channel error above 2/255.",
        "- **max**: the largest channel error over the counted pixels, in 1/255.",
        "- **NaN**: pixels with a NaN or an infinity in any channel, over all pixels.",
        "",
        "**Counted pixels.** A pixel is excluded when its 3×3 neighbourhood holds more than "
        "one *path signature* in the reference: the surfaces its pixel-centre ray meets "
        "bounce by bounce (a sphere, a plane, or the coplanar faces of one mesh) and, at "
        "each, which lights contribute (N·L > 0 and not in shadow). So silhouettes, shadow "
        "edges and terminators are excluded, also where a mirror shows them, because one "
        "float32 ulp decides those rays; acne, a wrong highlight, a crack between two mesh "
        "faces or a lost reflection inside a region the reference says is smooth is counted. "
        "The mask comes from the reference only. The *excl.* column gives its share.",
        "",
        f"**Bounds.** Robust fp32 (the product's kernel, the plain one-pixel kernel, and "
        "the robust build with `-cl-fast-relaxed-math`, so that switching it on stays "
        "guarded): "
        f"no NaN, at most {BEYOND_BOUND:.1%} of counted pixels beyond 2/255, hit/miss "
        "within the case's bound (0.1 % for every case here). Robust fp64: no NaN, nothing "
        "beyond 2/255, max error 10⁻⁶, no hit/miss difference. Naive fp32 is held to no "
        "bound; the tests assert that it *fails* where the literature says it does "
        "(`HardCase.naive_fails`), so the suite is shown to detect those failures.",
        "",
    ]


def result_lines(rows, fails) -> list[str]:
    """The results table, the variants it shows, and which cases fail the bounds."""
    lines = [
        "## Results",
        "",
        "Each cell: hit/miss · >2/255 · max (1/255) · NaN. **Bold**: fails the robust fp32 bounds.",
        "",
        "| case | what | excl. | " + " | ".join(SHOWN) + " |",
        "|---|---|---|" + "---|" * len(SHOWN),
    ]
    for name, case, judge, metrics in rows:
        cells = []
        for v in SHOWN:
            text = cell(metrics[v])
            cells.append(text if metrics[v].passes(case.hit_miss_bound) else f"**{text}**")
        lines.append(
            f"| {name} | {md(case.title)} | {judge.excluded.mean():.1%} | "
            + " | ".join(cells)
            + " |"
        )
    lines += [
        "",
        "Variants: *naive fp32* is `Renderer.render(scene, robust=False)` (textbook "
        "discriminant, world coordinates, fixed t_min = 10⁻⁴, no identity exclusion, "
        "pow(R·V, n)); *robust* is the default (stable roots, camera-relative float64 "
        "packing, identity exclusion, hit points snapped onto planes and triangles, a "
        "16-ulp offset, the sin² form of a sharp highlight); *fast-math fp32* is robust with "
        "`-cl-fast-relaxed-math`; *plain fp32* is the one-pixel brute-force kernel "
        "(the LANES = 1, no-BVH build of `kernels/cl/trace.cl`), robust.",
        "",
    ]
    if fails:
        lines += ["Failing the robust bounds: " + ", ".join(f"{n} ({v})" for n, v in fails), ""]
    else:
        lines += [
            "Robust fp32, fast-math fp32 and the plain kernel meet the bounds on every case.",
            "",
        ]
    return lines


def picture_lines(rows, pictures) -> list[str]:
    """Why each case is hard, and the pictures of the naive variant's failures."""
    lines = ["## Why each case is hard", "", "| case | what breaks |", "|---|---|"]
    lines += [f"| {name} | {md(case.why)} |" for name, case, _, _ in rows]
    lines += [
        "",
        "## Pictures of the failures",
        "",
        "Each strip: float64 reference · naive fp32 · robust fp32 · naive's error · robust's "
        "error (red: channel error, full red at 16/255; dim blue: excluded pixels).",
        "",
    ]
    for name, case, file, naive in pictures:
        lines += [
            f"**{name}** ({case.title}): naive {cell(naive)}",
            "",
            f"![{name}](img/{file})",
            "",
        ]
    return lines


KERNEL_FINDINGS = """## What the suite found in the kernel

Measured while the suite was written (robust fp32, 128×96 unless said); each was
fixed in the kernel, and the case now guards it:

| case | before | cause | fix |
|---|---|---|---|
| shininess 1e6 | 13.2 % beyond 2/255, max 154/255 | R·V near 1 rounds to a multiple of 2⁻²⁴; pow multiplies that error by n | cos near 1 through sin² = \\|R×V\\|² / (\\|R\\|²\\|V\\|²) and log1p (`phong_spec` in trace.cl, `phong_specular` in brass.h): 0.00 % |
| shininess 1e4 | 0.16 % beyond, max 2.3/255 (64×48) | the same | the same: 0.00 % |
| thin triangles 1e5 | 0.009 % beyond (1 pixel): a needle of a fan shadowed by its coplanar neighbour | o + t·d on a 0.1° sliver is ~1/sin(angle) ulps (10⁻⁴ at 3 units) off its plane: more than the offset covers | hit points of planes and triangles snapped onto their plane before the offset |
| telephoto 1e4 | 4.1 % beyond, max 21/255 | Wächter–Binder's 256-ulp offset is 0.25 units at 10⁴ from the camera: reflections and shadow rays start that far off | `OFFSET_ULPS` 16 (with identity exclusion and snapped hit points the offset only clears *other* surfaces through the point): 0.07 %; coincident surfaces seen from 10⁴ stay clean down to 4 ulps |
| telephoto 1e3 | 0.096 %, max 4.6/255 | the same | the same: 0.00 % |
| all fp64 cases | NaN on 10 of 16 cases, max 255/255 (an intermediate, uncommitted state of the packet kernel) | PoCL 3.1's `double8` pow returns inf or garbage for some inputs | the committed packet kernel takes the specular power as exp2(n·log2 x) (8b659d9) |

The plain kernel also took `normalize(cross(e1, e2))` in float32 for a triangle's
normal, which is NaN once a sliver's two edges round to parallel vectors (the 30
needles of *thin triangles 1e5* are such slivers: 10⁻⁹ wide); it now uses the
host's float64 unit normal, as the packet kernel does.

**The reference and coincident surfaces.** The float64 reference has no offset,
so a shadow ray leaving one of two identical surfaces stops on the other at
t ≈ ±10⁻¹⁶ about half the time: with shadows on, the reference renders 7 % of
the pixels of *coincident surfaces* as acne. The spec only forbids re-hitting
the primitive a ray leaves, so the reference is not wrong by the letter; the
case is judged by the reference's image of the same scene without the twins
(`HardCase.judge_build`), which is what the spec's intent ("must not hit their
own surface at t ≈ 0") asks of the kernel.
"""


if __name__ == "__main__":
    sys.exit(main())
