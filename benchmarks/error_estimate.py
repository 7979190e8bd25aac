"""Is the error estimate honest, and what does it cost?

    python -m benchmarks.error_estimate [--width 160 --height 120] [--cost] [--docs]

Coverage: on every hard case (``benchmarks/hard_cases.py``), the robust fp32
render's :func:`kernels.error_estimate.estimate_error` against the true share
of *all* pixels beyond 2/255 (display values) of

* the float64 reference (``kernels.reference``; for "coincident" the scene the
  judge renders): the share the estimate stands for;
* the full fp64 kernel render: the share the estimate samples directly.

A case is *covered* when the estimate's 95 % upper bound is at least the true
share.  ``--cost`` also times the estimate against the fp32 render at
1920 x 1080 for the seed scene and 100 spheres (median of 3 after a warm-up).
``--docs`` writes the tables between ``<!-- error_estimate:start -->`` and
``<!-- error_estimate:end -->`` in ``docs/accuracy.md``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np

from benchmarks.hard_cases import CASES, case_scene
from benchmarks.scenes import brass_sphere, many_spheres
from kernels.error_estimate import BAD_LEVEL, at_precision, display_values, estimate_error
from kernels.reference import render_reference
from kernels.render import Renderer

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs" / "accuracy.md"
START, END = "<!-- error_estimate:start -->", "<!-- error_estimate:end -->"


def true_share(image: np.ndarray, truth: np.ndarray) -> float:
    """Share of all pixels of ``image`` with a channel beyond 2/255 of ``truth``."""
    err = np.abs(display_values(image) - display_values(truth)).max(axis=2)
    err[~np.isfinite(image).all(axis=2)] = 1.0
    return float((err > BAD_LEVEL).mean())


def coverage(renderer: Renderer, width: int, height: int) -> list[dict]:
    rows = []
    for name in CASES:
        scene = case_scene(name, width, height)
        image = renderer.render(scene).image
        est = estimate_error(renderer, scene, image)
        ref = render_reference(case_scene(name, width, height, judge=True))
        fp64 = renderer.render(at_precision(scene, "fp64")).image
        row = {
            "case": name,
            "sample": est["sample"],
            "estimate": est["bad_share"],
            "upper": est["bad_share_upper95"],
            "true_ref": true_share(image, ref),
            "true_fp64": true_share(image, fp64),
        }
        row["covered_ref"] = row["upper"] >= row["true_ref"]
        row["covered_fp64"] = row["upper"] >= row["true_fp64"]
        rows.append(row)
        print(row, flush=True)
    return rows


def cost(renderer: Renderer, runs: int = 7) -> list[dict]:
    rows = []
    for name, scene in [("seed", brass_sphere()), ("100 spheres", many_spheres(100))]:
        renderer.render(scene)
        image = renderer.render(scene).image
        estimate_error(renderer, scene, image)  # builds the pixel-list variant
        render_s, est_s = [], []
        for _ in range(runs):
            t0 = time.perf_counter()
            image = renderer.render(scene).image
            render_s.append(time.perf_counter() - t0)
            est_s.append(estimate_error(renderer, scene, image)["seconds"])
        r, e = statistics.median(render_s), statistics.median(est_s)
        rows.append({"scene": name, "render_s": r, "estimate_s": e, "share": e / r})
        print(rows[-1], flush=True)
    return rows


def table(rows: list[dict], cost_rows: list[dict], width: int, height: int) -> str:
    lines = [
        f"Command: `python -m benchmarks.error_estimate --width {width} --height {height}"
        f"{' --cost' if cost_rows else ''} --docs`; shares are of all {width} x {height}"
        " pixels (display values, beyond 2/255).",
        "",
        "| case | sample | estimate | 95 % upper | true vs reference | true vs fp64 kernel "
        "| covered |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        ok = "yes" if r["covered_ref"] else "**no**"
        lines.append(
            f"| {r['case']} | {r['sample']} | {r['estimate']:.4f} | {r['upper']:.4f} "
            f"| {r['true_ref']:.4f} | {r['true_fp64']:.4f} | {ok} |"
        )
    covered = sum(r["covered_ref"] for r in rows)
    misses = [r["case"] for r in rows if not r["covered_ref"]]
    lines += [
        "",
        f"Covered (upper bound >= true share against the reference): {covered} of {len(rows)}"
        f" ({100 * covered / len(rows):.0f} %); against the fp64 kernel:"
        f" {sum(r['covered_fp64'] for r in rows)} of {len(rows)}."
        f" Misses: {', '.join(misses) if misses else 'none'}.",
    ]
    if cost_rows:
        lines += ["", "| scene (1920 x 1080) | fp32 render s | estimate s | share |",
                  "|---|---:|---:|---:|"]  # fmt: skip
        for c in cost_rows:
            lines.append(
                f"| {c['scene']} | {c['render_s']:.3f} | {c['estimate_s']:.3f} "
                f"| {100 * c['share']:.1f} % |"
            )
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--cost", action="store_true", help="time the estimate at 1080p too")
    ap.add_argument("--docs", action="store_true", help=f"write the tables into {DOCS.name}")
    args = ap.parse_args(argv)
    renderer = Renderer()
    rows = coverage(renderer, args.width, args.height)
    cost_rows = cost(renderer) if args.cost else []
    text = table(rows, cost_rows, args.width, args.height)
    print(text)
    if args.docs:
        doc = DOCS.read_text()
        head, _, rest = doc.partition(START)
        _, _, tail = rest.partition(END)
        DOCS.write_text(f"{head}{START}\n{text}\n{END}{tail}")


if __name__ == "__main__":
    main()
