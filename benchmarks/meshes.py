"""Real scenes: meshes, stage by stage, against Embree and POV-Ray, and the targets.

    python -m benchmarks.meshes --quick [--docs]   # under 6 minutes here: levels 4, 6, 8
    python -m benchmarks.meshes [--docs]           # every level 4..8, more runs, all peers
    python -m benchmarks.meshes --picture          # the icosphere picture of docs/accuracy.md

Meshes (``benchmarks/mesh_models.py``): icospheres of 5 120 to 1 310 720 flat
triangles, a displaced terrain of 1 310 720 smooth triangles written as PLY,
OBJ and GLB by trimesh, and 8 instances of the level-8 icosphere (10.5 M
triangles).  Each mesh is rendered at 1920×1080, 1 spp, one light, no
shadows or mirrors, so the kernel's work is primary hits and Phong shading.

Stages, each the median of ``--runs`` (the machine is shared): *read*
(``read_mesh`` of the file's bytes), *validate* (``parse_scene`` of the
document naming the asset, then the shape's checks, ``mesh_arrays``,
``with_arrays`` and ``check_limits``: what ``resolve_meshes`` does after
reading), *transform* (``triangle_array()``, and ``normal_array()`` when
smooth), *pack* (``pack_scene``), *BVH* (``device_scene``: rounding and the
BVH builds), *kernel* (``Renderer.render``'s ``kernel_seconds``) and the
device arrays' bytes per triangle.  Then a whole job through a real
``python -m service serve`` (SQLite, loopback, one worker): the asset is
uploaded first (not timed), then POST → succeeded for its first job (cold)
and the same scene again (warm).

Peers in the same run: Embree 4 through embreex, the kernel's primary rays
(``kernels.reference._camera_rays`` at pixel centres, in float32), first
hits, on 2 threads (two Python threads, each half the rays: ``run`` releases
the GIL), timed alternating with the kernel, after a warm-up; its scene
build separately.  The share of pixels whose hit or miss agrees between
``Renderer.primary_hits`` and Embree, and of those that hit the same
triangle.  POV-Ray 3.7 on a ``mesh2`` export of the same mesh and camera,
``+WT2``: the whole process and its own parse / trace split.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks import mesh_models as mm
from benchmarks.peers import povray
from benchmarks.peers.embree import Embree
from kernels.meshio import read_mesh
from kernels.meshresolve import mesh_arrays
from kernels.pack import device_scene, pack_scene
from kernels.reference import _camera_rays
from kernels.scene import Mesh, SceneLimits, check_limits, parse_scene

ROOT = Path(__file__).resolve().parents[1]
BIG = SceneLimits(max_primitives=50_000_000, max_vertices=50_000_000)
STAGES = ("read", "validate", "transform", "pack", "BVH", "kernel")
START, END = "<!-- meshes:start -->", "<!-- meshes:end -->"


def _median_time(fn, runs: int):
    """(median seconds of ``runs`` calls, the last result)."""
    times, out = [], None
    for _ in range(runs):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def asset_id(data: bytes) -> str:
    import hashlib

    return "sha256:" + hashlib.sha256(data).hexdigest()


def resolved_scene(doc: dict, data: bytes, fmt: str):
    """The scene of ``doc`` (meshes naming one asset) with the asset's arrays in it."""
    scene = parse_scene(doc, BIG)
    arrays = mesh_arrays(read_mesh(data, fmt, limits=None), data)
    objects = [o.with_arrays(arrays) if isinstance(o, Mesh) else o for o in scene.objects]
    return scene.model_copy(update={"objects": objects})


def host_stages(doc: dict, data: bytes, fmt: str, runs: int) -> tuple[dict, object]:
    """Seconds of read, validate, transform, pack and BVH (median of ``runs``)."""
    out = {}
    out["read"], mesh_data = _median_time(lambda: read_mesh(data, fmt, limits=None), runs)

    def validate():
        scene = parse_scene(doc, BIG)
        arrays = mesh_arrays(mesh_data, data)
        objs = [o.with_arrays(arrays) if isinstance(o, Mesh) else o for o in scene.objects]
        scene = scene.model_copy(update={"objects": objs})
        check_limits(scene, BIG)
        return scene

    out["validate"], scene = _median_time(validate, runs)
    mesh = scene.objects[0]
    out["transform"], _ = _median_time(lambda: (mesh.triangle_array(), mesh.normal_array()), runs)
    out["pack"], packed = _median_time(lambda: pack_scene(scene), runs)
    out["BVH"], dev = _median_time(lambda: device_scene(packed, np.float32, bvh=True), runs)
    a = dev.arrays
    n = a["n_triangles"] + (int(a["instance_info"][:, 3].sum()) if a["n_instances"] else 0)
    out["triangles"] = n
    out["device_bytes"] = sum(v.nbytes for v in a.values() if isinstance(v, np.ndarray))
    return out, scene


# -- Embree -------------------------------------------------------------------------


def pixel_rays(scene) -> tuple[np.ndarray, np.ndarray]:
    """The kernel's primary rays through the pixel centres, row-major, float32."""
    cam = scene.camera
    pix = np.arange(cam.width * cam.height)
    o, d = _camera_rays(scene, pix % cam.width + 0.5, pix // cam.width + 0.5)
    return o.astype(np.float32), d.astype(np.float32)


def kernel_and_embree(renderer, scene, runs: int, embree: Embree | None) -> dict:
    """Kernel seconds and Embree's first-hit seconds, alternating, after a warm-up each."""
    o, d = pixel_rays(scene)
    first = renderer.render(scene).stats  # builds the program (or finds it)
    out = {"program_built": first["program_built"], "render": [], "kernel": [], "embree": []}
    if embree is not None:
        embree.hits(o, d)
    for _ in range(runs):
        stats = renderer.render(scene).stats
        out["render"].append(stats["render_seconds"])
        out["kernel"].append(stats["kernel_seconds"])
        if embree is not None:
            t = time.perf_counter()
            embree.hits(o, d)
            out["embree"].append(time.perf_counter() - t)
    result = {
        k: statistics.median(v) if v else None for k, v in out.items() if k != "program_built"
    }
    if embree is not None:
        ours = renderer.primary_hits(scene).ravel()
        theirs = embree.hits(o, d)
        both = (ours >= 0) & (theirs >= 0)
        result["agree"] = float(np.mean((ours >= 0) == (theirs >= 0)))
        result["same_triangle"] = float(np.mean(ours[both] == theirs[both])) if both.any() else 1.0
        result["embree_build"] = embree.build_seconds
    return result


# -- POV-Ray -------------------------------------------------------------------------


def povray_time(scene) -> dict | None:
    if not povray.available():
        return None
    t = povray.render(scene, threads=2, sdl=povray.mesh2_sdl(scene))
    return {"wall": t.wall_seconds, "parse": t.parse_seconds, "trace": t.trace_seconds}


# -- the whole job ---------------------------------------------------------------------


def job_times(data: bytes, media: str, doc: dict) -> dict:
    """POST → succeeded of the asset's first job (cold) and of the same job again (warm)."""
    from benchmarks.service_overhead import Server

    with tempfile.TemporaryDirectory(prefix="brass-meshes-") as tmp:
        server = Server(Path(tmp) / "data", workers=1, poll_seconds=0.1)
        try:
            warm_up = json.loads((ROOT / "examples" / "brass-sphere.json").read_text())
            server.wait(server.submit(json.dumps(warm_up).encode()), 0.02)  # the worker is up
            r = server.client.post("/v1/assets", content=data, headers={"Content-Type": media})
            r.raise_for_status()
            body = json.dumps({**doc, "objects": [
                {**o, "asset": r.json()["id"]} for o in doc["objects"]]}).encode()  # fmt: skip
            out = {}
            for label in ("cold", "warm"):
                t = time.perf_counter()
                job = server.wait(server.submit(body), 0.02)
                out[label] = {"wall": time.perf_counter() - t, **job["stats"]}
            return out
        finally:
            server.close()


# -- one mesh, every stage ---------------------------------------------------------------


def measure(renderer, model: mm.MeshModel, args, *, fmt="ply", camera=None, instances=1,
            embree=True, pov=False, job=False) -> dict:  # fmt: skip
    """Every stage of one mesh scene at ``args.size``; peers and the job where asked."""
    data = mm.mesh_files(model, (fmt,))[fmt]
    w, h = args.size
    doc = mm.mesh_doc({"asset": asset_id(data)}, width=w, height=h, camera=camera,
                      instances=instances)  # fmt: skip
    row, scene = host_stages(doc, data, fmt, args.runs)
    row.update(name=model.name if instances == 1 else f"{instances} × {model.name}",
               file_bytes=len(data), smooth=model.normals is not None)  # fmt: skip
    peer = Embree(scene.objects[0].triangle_array()) if embree and instances == 1 else None
    try:
        row.update(kernel_and_embree(renderer, scene, args.runs, peer))
    finally:
        if peer is not None:
            peer.close()
    if pov:
        row["pov"] = povray_time(scene)
    if job:
        row["job"] = job_times(data, mm.MEDIA[fmt], doc)
    return row


def read_formats(model: mm.MeshModel, runs: int) -> list[dict]:
    """``read_mesh`` of the model written as PLY, OBJ and GLB: seconds and size."""
    rows = []
    for fmt, data in mm.mesh_files(model).items():
        seconds, _ = _median_time(lambda d=data, f=fmt: read_mesh(d, f, limits=None), runs)
        rows.append({"format": fmt.upper(), "bytes": len(data), "read": seconds,
                     "triangles": model.triangles})  # fmt: skip
    return rows


# -- tables, targets, plot ---------------------------------------------------------------


def _s(x) -> str:
    from benchmarks.speed_tables import fmt_s

    return fmt_s(x)


def _us(seconds, n) -> str:
    return "—" if seconds is None else f"{_s(seconds)} · {seconds / n * 1e6:.2f}"


def stages_table(rows: list[dict]) -> list[str]:
    head = "| mesh | triangles | " + " | ".join(STAGES) + " | render_seconds | device B/triangle |"
    out = [head, "|---" * (len(STAGES) + 4) + "|"]
    for r in rows:
        n = r["triangles"]
        cells = " | ".join(_us(r.get(k), n) for k in STAGES)
        out.append(f"| {r['name']}{' (smooth)' if r['smooth'] else ''} | {n:,} | {cells} | "
                   f"{_s(r.get('render'))} | {r['device_bytes'] / n:.1f} |")  # fmt: skip
    return out


def peers_table(rows: list[dict]) -> list[str]:
    out = ["| mesh | kernel | Embree, 2 threads | kernel / Embree | Embree build | hit/miss agree "
           "| same triangle | POV-Ray whole | its parse | its trace |", "|---" * 10 + "|"]  # fmt: skip
    for r in rows:
        if r.get("embree") is None:
            continue
        pov = r.get("pov") or {}
        out.append(f"| {r['name']} | {_s(r['kernel'])} | {_s(r['embree'])} | "
                   f"{r['kernel'] / r['embree']:.2f}× | {_s(r['embree_build'])} | "
                   f"{r['agree']:.4%} | {r['same_triangle']:.2%} | {_s(pov.get('wall'))} | "
                   f"{_s(pov.get('parse'))} | {_s(pov.get('trace'))} |")  # fmt: skip
    return out


def jobs_table(rows: list[dict]) -> list[str]:
    out = ["| mesh | job | POST → succeeded | outside the render | render_seconds | bvh_seconds "
           "| kernel_seconds | render / kernel | program built |", "|---" * 9 + "|"]  # fmt: skip
    for r in rows:
        for label, j in (r.get("job") or {}).items():
            outside = j["wall"] - j["render_seconds"]
            out.append(f"| {r['name']} | {label} | {_s(j['wall'])} | {_s(outside)} | "
                       f"{_s(j['render_seconds'])} | "
                       f"{_s(j['bvh_seconds'])} | {_s(j['kernel_seconds'])} | "
                       f"{j['render_seconds'] / j['kernel_seconds']:.2f}× | "
                       f"{j['program_built']} |")  # fmt: skip
    return out


def formats_table(rows: list[dict]) -> list[str]:
    out = ["| terrain file | size | read_mesh | µs/triangle |", "|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['format']} | {r['bytes'] / 2**20:.1f} MiB | {_s(r['read'])} | "
                   f"{r['read'] / r['triangles'] * 1e6:.2f} |")  # fmt: skip
    return out


def instances_lines(one: dict, many: dict) -> list[str]:
    """What N instances of a mesh cost against the mesh alone."""
    mib = 2**20
    return [f"{many['name']} ({many['triangles']:,} triangles) against {one['name']} alone: "
            f"device arrays {many['device_bytes'] / mib:.1f} MiB vs {one['device_bytes'] / mib:.1f} "
            f"MiB ({many['device_bytes'] / one['device_bytes']:.2f}×), BVH {_s(many['BVH'])} vs "
            f"{_s(one['BVH'])}, kernel {_s(many['kernel'])} vs {_s(one['kernel'])}."]  # fmt: skip


def _verdict(ok: bool) -> str:
    return "**PASS**" if ok else "**MISS**"


def targets(row: dict, formats: list[dict] = ()) -> list[str]:
    """The issue's targets for one 1.31 M-triangle row (and its file formats), PASS or MISS."""
    n, out = row["triangles"], []
    if row.get("embree"):
        ratio = row["kernel"] / row["embree"]
        out.append(
            (
                "kernel ≤ 1.25× Embree's primary hits",
                f"{ratio:.2f}× ({_s(row['kernel'])} vs {_s(row['embree'])})",
                ratio <= 1.25,
            )
        )
    for label, j in (row.get("job") or {}).items():
        if label == "warm":
            ratio = j["render_seconds"] / j["kernel_seconds"]
            out.append(
                (
                    "repeat job's render_seconds ≤ 1.25× its kernel_seconds",
                    f"{ratio:.2f}×",
                    ratio <= 1.25,
                )
            )
        else:
            out.append(
                (
                    "first job of a fresh asset ≤ 3 s, POST → succeeded",
                    _s(j["wall"]),
                    j["wall"] <= 3,
                )
            )
    out.append(("BVH build ≤ 0.5 s", _s(row["BVH"]), row["BVH"] <= 0.5))
    per = row["device_bytes"] / n
    out.append(("≤ 80 bytes per triangle", f"{per:.1f}", per <= 80))
    for k in STAGES[: STAGES.index("BVH")]:
        us = row[k] / n * 1e6
        out.append((f"{k} ≤ 1 µs/triangle", f"{us:.2f} µs", us <= 1))
    for f in formats:
        us = f["read"] / f["triangles"] * 1e6
        out.append((f"read {f['format']} ≤ 1 µs/triangle", f"{us:.2f} µs", us <= 1))
    return [f"| {row['name']} | {what} | {got} | {_verdict(ok)} |" for what, got, ok in out]


def plot(rows: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    n = [r["triangles"] for r in rows]
    for k in STAGES + ("embree", "embree_build"):
        ys = [r.get(k) for r in rows]
        if all(y is not None for y in ys):
            label = {"embree": "Embree first hits (2 threads)", "embree_build": "Embree build"}
            ax.plot(n, ys, "o-" if k in STAGES else "s--", label=label.get(k, k))
    ax.set(xscale="log", yscale="log", xlabel="triangles", ylabel="seconds (median)",
           title="Icospheres at 1920×1080, stage by stage")  # fmt: skip
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


# -- the run ----------------------------------------------------------------------------


def run(args, renderer=None, log=print) -> str:
    """Every section; the markdown of the results."""
    from kernels.render import Renderer

    renderer = renderer or Renderer()
    t0, load0 = time.perf_counter(), os.getloadavg()[0]
    icos = []
    for level in args.levels:
        log(f"{time.perf_counter() - t0:5.0f} s: icosphere {level}")
        icos.append(measure(renderer, mm.icosphere(level), args, pov=args.pov,
                            job=level == max(args.levels) and args.service))  # fmt: skip
    log(f"{time.perf_counter() - t0:5.0f} s: terrain")
    land = mm.terrain(*args.terrain)
    # OBJ text is the slow reader: once is enough for its row in a quick run
    formats = read_formats(land, 1 if args.quick else args.runs)
    real = [measure(renderer, land, args, camera=mm.TERRAIN_CAMERA, pov=args.pov,
                    job=args.service and not args.quick)]  # fmt: skip
    log(f"{time.perf_counter() - t0:5.0f} s: instances")
    real.append(measure(renderer, mm.icosphere(max(args.levels)), args, instances=args.instances,
                        embree=False))  # fmt: skip
    w, h = args.size
    lines = [f"{w}×{h}, 1 spp, {args.runs} runs a point, device `{renderer.device_name}`, "
             f"load average {load0:.1f} before and {os.getloadavg()[0]:.1f} after; whole run "
             f"{time.perf_counter() - t0:.0f} s. Cells: seconds · µs per triangle.", ""]  # fmt: skip
    lines += stages_table(icos + real) + [""] + formats_table(formats) + [""]
    lines += peers_table(icos + real[:1]) + [""]
    if args.service:
        lines += jobs_table(icos + real) + [""]
    lines += instances_lines(icos[-1], real[1]) + [""]
    lines += ["| mesh | target | measured | |", "|---|---|---|---|"]
    lines += targets(icos[-1]) + targets(real[0], formats)
    if args.plot:
        plot(icos, args.plot)
        lines += ["", f"Plot: `{os.path.relpath(args.plot, ROOT)}`."]
    return "\n".join(lines) + "\n"


def write_docs(text: str, command: str) -> None:
    path = ROOT / "docs" / "benchmarks.md"
    doc = path.read_text()
    body = f"{START}\nCommand: `{command}`, run {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.\n\n{text}{END}"
    if START in doc:
        doc = doc[: doc.index(START)] + body + doc[doc.index(END) + len(END) :]
    else:
        doc = doc.rstrip() + "\n\n" + body + "\n"
    path.write_text(doc)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--quick",
        action="store_true",
        help="levels 4, 6, 8; 3 runs; no POV-Ray; the job of the icosphere only",
    )
    ap.add_argument("--runs", type=int, help="runs a point (default 3 quick, 5 full)")
    ap.add_argument("--levels", type=int, nargs="+", help="icosphere levels (default 4..8)")
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--instances", type=int, default=8)
    ap.add_argument("--terrain", type=int, nargs=2, default=(1025, 641), metavar=("NX", "NY"))
    ap.add_argument("--no-service", dest="service", action="store_false")
    ap.add_argument("--docs", action="store_true", help="write the results into docs/benchmarks.md")
    ap.add_argument("--plot", type=Path, default=ROOT / "docs" / "img" / "mesh-stages.png")
    ap.add_argument("--picture", action="store_true", help="only the icosphere picture")
    args = ap.parse_args(argv)
    args.runs = args.runs or (3 if args.quick else 5)
    args.levels = args.levels or ([4, 6, 8] if args.quick else [4, 5, 6, 7, 8])
    args.size = tuple(int(x) for x in args.size.lower().split("x"))
    args.pov = not args.quick and povray.available()
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.picture:
        from benchmarks.icosphere_picture import main as picture

        return picture()
    text = run(args, log=lambda *a: print(*a, file=sys.stderr, flush=True))
    print(text)
    if args.docs:
        write_docs(text, "python -m benchmarks.meshes " + " ".join(argv or sys.argv[1:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
