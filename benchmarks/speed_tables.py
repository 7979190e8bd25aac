"""The speed benchmark's tables, plot, target checks and docs section (``benchmarks.speed`` runs them).

Times are medians of the rounds; ratios are a peer's time over its Brass
counterpart.
"""

from __future__ import annotations

import datetime as _dt
import math
import statistics
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from benchmarks.speed import HeadToHead

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs" / "benchmarks.md"
START, END = "<!-- speed:start -->", "<!-- speed:end -->"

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
