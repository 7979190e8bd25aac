"""Mitsuba 3 (``llvm_ad_rgb``) as a peer: the nearest equivalent of a Brass scene.

    benchmarks/.peers-venv/bin/python benchmarks/peers/mitsuba.py SCENE.json \
        [--runs 5] [--bsdf diffuse|roughplastic] [--threads 2] [-o OUT.exr]

prints the timings as JSON.  It runs in the peers' own venv
(``bash benchmarks/peers/install.sh``), never in Brass's environment, and so
imports nothing from Brass: it reads the scene document as plain JSON (the
presets from ``kernels/materials.json``).

Mitsuba is a physically based renderer, so "equivalent" is approximate:

* Camera: ``perspective`` with ``fov_axis: y`` = fov_y, the same look-at
  frame; 1 sample per pixel from the ``independent`` sampler (a random
  position inside each pixel, where Brass takes the pixel centre); box filter.
* Light: a ``point`` emitter.  Its radiant intensity falls off with 1/d² and
  a diffuse BSDF divides by π, so the intensity is set to I·π·d² with d the
  distance from the light to the centre of the objects: the diffuse term then
  matches Brass's at that distance.
* Integrator: ``direct`` with one emitter sample and no BSDF sample (a point
  light cannot be hit by a BSDF sample): one shadow ray per hit, which Mitsuba
  always traces; Brass's brass sphere has shadows off.
* Material: ``diffuse`` with reflectance K_d (the default), or
  ``roughplastic`` (K_d under a GGX coat, the nearest thing to a Phong
  highlight; Mitsuba 3 has no Phong BSDF).  There is no ambient term.
* Planes become large two-sided rectangles; triangles and meshes are not
  translated (no benchmark scene of this script uses them).

Times: ``load_seconds`` (``mi.load_dict``), ``first_seconds`` (the first
render in the process: tracing plus the LLVM compile, or a hit in Dr.Jit's
on-disk kernel cache), ``render_seconds`` (each warm render after it, the
kernel cached in memory; the Python-side tracing of the render is still in
each), ``process_seconds`` (from the start of this script, ``import
mitsuba`` included, to the end of the first render).
"""

from __future__ import annotations

import time

T0 = time.perf_counter()

import argparse  # noqa: E402
import glob  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
# Run as a script, this file's folder heads sys.path and its name would hide
# the real ``mitsuba`` package: take the folder off
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != HERE]

# Dr.Jit 1.5 needs LLVM newer than Debian 12's default 15 (whose backend
# cannot select the fminimum it emits); Debian's libllvm19 works.
LLVM_CANDIDATES = ["/usr/lib/*-linux-gnu/libLLVM.so.19*", "/usr/lib/*-linux-gnu/libLLVM-19.so"]


def find_llvm() -> str | None:
    for pattern in LLVM_CANDIDATES:
        hits = sorted(glob.glob(pattern))
        if hits:
            return hits[0]
    return None


def _material(doc: dict, name: str) -> dict:
    if name in doc.get("materials", {}):
        return doc["materials"][name]
    return json.loads((ROOT / "kernels" / "materials.json").read_text())["materials"][name]


def _sub(a, b):
    return [x - y for x, y in zip(a, b, strict=True)]


def scene_dict(doc: dict, bsdf: str = "diffuse") -> dict:
    """A Mitsuba scene dictionary for the Brass scene document ``doc``."""
    import mitsuba as mi

    T = mi.ScalarTransform4f
    out: dict = {
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
        "sensor": _sensor(doc["camera"], T),
    }
    bsdfs = {name: _bsdf(doc, name, bsdf) for name in {o["material"] for o in doc["objects"]}}
    for i, o in enumerate(doc["objects"]):
        out[f"o{i}"] = _shape(i, o, T)
    for name, b in bsdfs.items():
        out[f"m_{name}"] = {"type": "twosided", "id": f"m_{name}", "bsdf": b}
    centre = _centre(doc)
    for i, light in enumerate(doc.get("lights", [])):
        out[f"l{i}"] = _emitter(light, centre)
    return out


def _sensor(cam: dict, T) -> dict:
    """A perspective camera with the Brass camera's frame, one sample a pixel."""
    return {
        "type": "perspective",
        "fov": cam.get("fov_y", 45),
        "fov_axis": "y",
        "to_world": T().look_at(
            origin=cam["position"], target=cam["look_at"], up=cam.get("up", [0, 1, 0])
        ),
        "sampler": {"type": "independent", "sample_count": 1},
        "film": {
            "type": "hdrfilm",
            "width": cam["width"],
            "height": cam["height"],
            "rfilter": {"type": "box"},
            "pixel_format": "rgb",
        },
    }


def _centre(doc: dict) -> list[float]:
    """The mean of the spheres' centres (the origin without spheres): where the
    point lights' intensity is matched."""
    spheres = [o for o in doc["objects"] if o["type"] == "sphere"]
    if not spheres:
        return [0.0, 0.0, 0.0]
    return [sum(o["center"][i] for o in spheres) / len(spheres) for i in range(3)]


def _bsdf(doc: dict, name: str, bsdf: str) -> dict:
    """The BSDF of material ``name``: its K_d, bare or under a rough coat."""
    kd = _material(doc, name)["diffuse"]
    if bsdf == "diffuse":
        return {"type": "diffuse", "reflectance": {"type": "rgb", "value": kd}}
    return {
        "type": "roughplastic",
        "diffuse_reflectance": {"type": "rgb", "value": kd},
        "alpha": 0.2,
    }


def _shape(i: int, o: dict, T) -> dict:
    """Object ``i`` (a sphere or a plane) as a Mitsuba shape."""
    ref = {"type": "ref", "id": f"m_{o['material']}"}
    if o["type"] == "sphere":
        return {"type": "sphere", "center": o["center"], "radius": o["radius"], "bsdf": ref}
    if o["type"] == "plane":
        n = o["normal"]
        length = math.sqrt(sum(c * c for c in n))
        n = [c / length for c in n]
        # A rectangle is the z = 0 square [-1, 1]²: scale it, turn +z to n, move it
        to_world = T().translate(o["point"]) @ T().look_at(
            origin=[0, 0, 0], target=n, up=[0, 0, 1] if abs(n[2]) < 0.9 else [1, 0, 0]
        ) @ T().scale([1e3, 1e3, 1])  # fmt: skip
        return {"type": "rectangle", "to_world": to_world, "bsdf": ref}
    raise ValueError(f"objects[{i}]: {o['type']} is not translated to Mitsuba")


def _emitter(light: dict, centre: list[float]) -> dict:
    """A point or directional emitter whose diffuse term matches Brass's at ``centre``."""
    colour = [c * light.get("intensity", 1.0) for c in light.get("color", [1, 1, 1])]
    if light["type"] == "point":
        d2 = sum(c * c for c in _sub(light["position"], centre))
        return {"type": "point", "position": light["position"],
                "intensity": {"type": "rgb", "value": [c * math.pi * d2 for c in colour]}}  # fmt: skip
    return {"type": "directional", "direction": light["direction"],
            "irradiance": {"type": "rgb", "value": [c * math.pi for c in colour]}}  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", help="a Brass scene document (JSON)")
    ap.add_argument("--runs", type=int, default=5, help="warm renders after the first")
    ap.add_argument("--bsdf", choices=["diffuse", "roughplastic"], default="diffuse")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("-o", "--output", help="write the last image here (EXR, linear)")
    args = ap.parse_args(argv)

    if "DRJIT_LIBLLVM_PATH" not in os.environ and (llvm := find_llvm()):
        os.environ["DRJIT_LIBLLVM_PATH"] = llvm
    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    dr.set_thread_count(args.threads)
    doc = json.loads(Path(args.scene).read_text())

    t = time.perf_counter()
    scene = mi.load_dict(scene_dict(doc, args.bsdf))
    load = time.perf_counter() - t

    def once():
        t = time.perf_counter()
        img = mi.render(scene, spp=1, seed=0)
        dr.eval(img)
        dr.sync_thread()
        return time.perf_counter() - t, img

    first, img = once()
    process = time.perf_counter() - T0
    warm = []
    for _ in range(args.runs):
        seconds, img = once()
        warm.append(seconds)
    if args.output:
        mi.util.write_bitmap(args.output, img)
    print(json.dumps({
        "mitsuba": mi.__version__, "drjit": dr.__version__, "variant": mi.variant(),
        "llvm": os.environ.get("DRJIT_LIBLLVM_PATH"), "threads": dr.thread_count(),
        "bsdf": args.bsdf, "load_seconds": load, "first_seconds": first,
        "process_seconds": process, "render_seconds": warm,
        "median_seconds": statistics.median(warm) if warm else None,
    }))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
