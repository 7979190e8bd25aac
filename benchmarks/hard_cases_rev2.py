"""The Revision 2 hard cases: smooth normals, transforms, ellipsoids, instances, OBJ polygons.

Part of :data:`benchmarks.hard_cases.CASES` (that module adds
:func:`rev2_cases` at its end).  The scenes use its building blocks, looked
up when a scene is built, so either module may be imported first.  Same bounds as the
others: robust fp32 within 2/255 on all but 0.1 % of the counted pixels, no
NaN; fp64 within 1e-6.
"""

from __future__ import annotations

import math

import numpy as np
import trimesh

from kernels.meshio import read_mesh

__all__ = ["rev2_cases"]


def _hc():
    """The hard cases' building blocks (_doc, _plane, ...), which these scenes use."""
    from benchmarks import hard_case_scenes

    return hard_case_scenes


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _rotation(axis, angle_deg) -> np.ndarray:
    k = _unit(axis)
    a = math.radians(angle_deg)
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * cross + (1 - math.cos(a)) * cross @ cross


def _affine(m, t) -> list:
    return [[float(x) for x in row] for row in np.hstack([m, np.asarray(t, float)[:, None]])]


def _smooth_ico(subdivisions: int, material: str, transform: list) -> dict:
    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    return {"type": "mesh", "vertices": ico.vertices.tolist(), "faces": ico.faces.tolist(),
            "normals": ico.vertex_normals.tolist(), "material": material,
            "transform": transform}  # fmt: skip


def _far_camera(far, eye, at, fov=40) -> dict:
    return {"position": list(far + eye), "look_at": list(far + at), "fov_y": fov}


def smooth_far(distance: float):
    """Smooth icospheres, squashed and turned, and a floor, ``distance`` from the origin."""

    def build(w, h):
        hc = _hc()
        far = distance * hc.DIAGONAL
        squash = _rotation([1, 0.4, 0.2], 30) @ np.diag([1.3, 0.7, 1.0])
        objects = [
            hc._plane(far + [0, -1, 0], [0, 1, 0], "floor"),
            _smooth_ico(3, "matte", _affine(squash, far + [-0.9, -0.2, 0])),
            _smooth_ico(1, "mirror", _affine(np.eye(3) * 0.7, far + [1.3, -0.3, 0.4])),
        ]
        lights = [hc._point(far + [-3, 5, 4], 0.9), hc._sun([0.5, -1, -0.4], 0.4)]
        cam = _far_camera(far, [0, 1.2, 5.5], [0, -0.2, 0])
        return hc._doc(w, h, cam, objects, lights, shadows=True, max_depth=2)

    return build


def ellipsoids(w, h):
    """Ellipsoids turned about skew axes with scales up to 1:12, mirrors among them."""
    hc = _hc()
    rng = np.random.default_rng(11)
    objects = [hc._plane([0, -1, 0], [0, 1, 0], "floor")]
    for i, material in enumerate(["mirror", "blue", "red", "mirror", "matte"]):
        scale = np.diag([1.2, 0.1 + 0.25 * i, 0.6])
        m = _rotation(rng.normal(size=3), rng.uniform(10, 170)) @ scale
        centre = [-2.4 + 1.2 * i, 0.2 + 0.1 * i, -0.5 * (i % 2)]
        objects.append({"type": "sphere", "center": [0, 0, 0], "radius": 1.0,
                        "material": material, "transform": _affine(m, centre)})  # fmt: skip
    cam = {"position": [0.0, 1.8, 6.0], "look_at": [0.0, 0.0, 0.0], "fov_y": 45}
    lights = [hc._point([-3, 5, 4], 0.9), hc._sun([0.5, -1, -0.4], 0.4)]
    return hc._doc(w, h, cam, objects, lights, shadows=True, max_depth=3)


def instances_far(distance: float):
    """Eight instances of one smooth shape and one flat one, mirrors among them, far away."""

    def build(w, h):
        hc = _hc()
        far = distance * hc.DIAGONAL
        ico = trimesh.creation.icosphere(subdivisions=2)
        box = trimesh.creation.box()
        shape = {"vertices": ico.vertices.tolist(), "faces": ico.faces.tolist(),
                 "normals": ico.vertex_normals.tolist()}  # fmt: skip
        flat = {"vertices": box.vertices.tolist(), "faces": box.faces.tolist()}
        objects = [hc._plane(far + [0, -1, 0], [0, 1, 0], "floor")]
        rng = np.random.default_rng(5)
        for i in range(8):
            m = _rotation(rng.normal(size=3), 40 * i) @ np.diag(rng.uniform(0.3, 0.6, 3))
            t = far + [-2.8 + 0.8 * i, -0.4 + 0.1 * (i % 3), -1.0 * (i % 2)]
            material = "mirror" if i % 3 == 0 else ["blue", "red", "matte"][i % 3]
            base = flat if i % 4 == 3 else shape
            objects.append({"type": "mesh", **base, "material": material,
                            "transform": _affine(m, t)})  # fmt: skip
        lights = [hc._point(far + [-3, 5, 4], 0.9), hc._sun([0.5, -1, -0.4], 0.4)]
        cam = _far_camera(far, [0, 1.5, 5.5], [0, -0.3, 0], fov=50)
        return hc._doc(w, h, cam, objects, lights, shadows=True, max_depth=2)

    return build


def _obj_text(sides: int) -> str:
    """A ``sides``-gon prism as OBJ: smooth sides (quads), flat polygon caps, per-corner normals."""
    angles = 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    lines = [f"v {x:.9f} {y:.9f} {z}" for z in (-0.5, 0.5) for x, y in ring]
    lines += [f"vn {x:.9f} {y:.9f} 0" for x, y in ring] + ["vn 0 0 -1", "vn 0 0 1"]
    for i in range(sides):
        j = (i + 1) % sides
        a, b, c, d = i + 1, j + 1, sides + j + 1, sides + i + 1
        lines.append(f"f {a}//{i + 1} {b}//{j + 1} {c}//{j + 1} {d}//{i + 1}")
    bottom, top = sides + 1, sides + 2
    lines.append("f " + " ".join(f"{i + 1}//{bottom}" for i in reversed(range(sides))))
    lines.append("f " + " ".join(f"{sides + i + 1}//{top}" for i in range(sides)))
    return "\n".join(lines) + "\n"


def obj_polygons(w, h):
    """OBJ prisms read by kernels.meshio: fan-triangulated 24-gon caps, per-corner normals."""
    hc = _hc()
    data = read_mesh(_obj_text(24).encode(), "obj")
    mesh = {"vertices": data.vertices, "faces": data.faces, "normals": data.normals}
    objects = [hc._plane([0, -1, 0], [0, 1, 0], "floor")]
    turns = [([1, 0, 0], 70, [-1.3, -0.1, 0], "red"), ([0.3, 1, 0.2], 40, [1.2, 0, -0.3], "mirror")]
    for axis, angle, t, material in turns:
        m = _rotation(axis, angle) @ np.diag([0.9, 0.9, 1.6])
        objects.append({"type": "mesh", **mesh, "material": material, "transform": _affine(m, t)})
    cam = {"position": [0.0, 1.6, 5.5], "look_at": [0.0, -0.1, 0.0], "fov_y": 45}
    lights = [hc._point([-3, 5, 4], 0.9), hc._sun([0.5, -1, -0.4], 0.4)]
    return hc._doc(w, h, cam, objects, lights, shadows=True, max_depth=2)


def grazing_smooth(w, h):
    """A sheet of wavy vertex normals seen at 1-3 degrees, a sun 4 degrees above it, mirrored.

    The interpolated normal leans up to 30 degrees off the geometric one: the
    flip to Ng's side, N·L of the skimming light and mirror rays that head
    into the sheet they leave are all exercised.
    """
    hc = _hc()
    n = 9
    xs, zs = np.meshgrid(np.linspace(-6, 6, n), np.linspace(-30, 2, n))
    verts = np.stack([xs.ravel(), np.zeros(n * n), zs.ravel()], axis=1)
    rng = np.random.default_rng(9)
    normals = np.column_stack(
        [rng.normal(0, 0.3, n * n), np.ones(n * n), rng.normal(0, 0.3, n * n)]
    )
    quads = [(i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1)
             for i in range(n - 1) for j in range(n - 1)]  # fmt: skip
    faces = [f for a, b, c, d in quads for f in ([a, c, b], [b, c, d])]
    sheet = {"type": "mesh", "vertices": verts.tolist(), "faces": faces,
             "normals": normals.tolist(), "material": "floor"}  # fmt: skip
    objects = [sheet, _smooth_ico(2, "blue", _affine(np.eye(3) * 0.6, [0.5, 0.6, -6]))]
    cam = {"position": [0.0, 0.25, 1.5], "look_at": [0.0, 0.0, -10.0], "fov_y": 30}
    sun = [0.3, -math.sin(math.radians(4)), -math.cos(math.radians(4))]
    lights = [hc._sun(sun, 0.8), hc._point([2, 0.4, -4], 0.5)]
    return hc._doc(w, h, cam, objects, lights, shadows=True, max_depth=1)


def rev2_cases() -> list:
    """The Revision 2 cases, as :class:`benchmarks.hard_cases.HardCase` values."""
    from benchmarks.hard_cases import HardCase as hard_case

    # (name, title, why, build[, keyword fields such as naive_fails])
    return [hard_case(*c[:4], **(c[4] if len(c) > 4 else {})) for c in _CASES]


_CASES = [
    (
        "smooth mesh 1e5",
        "smooth icospheres (vertex normals), squashed and turned, 10⁵ from the origin",
        "vertices and normals transformed on the host in float64, camera-relative, before"
        " rounding; Ns interpolated in float32",
        smooth_far(1e5),
        {"naive_fails": {"beyond": 0.05}},
    ),
    (
        "ellipsoids",
        "five ellipsoids under skew rotations, scales to 1:12, mirrors",
        "the ray mapped by A⁻¹ to the unit sphere: d' is not unit (a ≠ 1); the normal"
        " (A⁻¹)ᵀ u; self-exclusion of a closed surface left inwards or outwards",
        ellipsoids,
    ),
    (
        "instances 1e5",
        "eight instances of two shapes, turned and scaled, mirrors, 10⁵ from the origin",
        "one shape under many transforms far from the origin; mirrors between instances",
        instances_far(1e5),
        {"naive_fails": {"beyond": 0.005}},
    ),
    (
        "OBJ polygons",
        "OBJ prisms with 24-gon caps (fan-triangulated) and per-corner normals",
        "fan triangles of a polygon are slivers; a corner has one normal per face",
        obj_polygons,
    ),
    (
        "grazing smooth",
        "a sheet with wavy vertex normals at 1–3°, a sun 4° above it, mirrored",
        "Ns facing away from the viewer or the light near grazing; mirror rays from Ns"
        " head into the surface they leave",
        grazing_smooth,
    ),
]


def main(argv=None) -> int:
    """Print the Markdown rows of docs/accuracy.md's Revision 2 section for these cases.

    python -m benchmarks.hard_cases_rev2 [--width 128 --height 96]
    """
    import argparse

    from benchmarks.accuracy_report import SHOWN, cell, md
    from benchmarks.hard_cases import case_scene
    from benchmarks.hard_cases_judge import Judge, measure, render_variant
    from kernels.render import Renderer

    ap = argparse.ArgumentParser(description="Revision 2 hard cases -> Markdown rows")
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    args = ap.parse_args(argv)
    renderer = Renderer()
    print("| case | what | excl. | " + " | ".join(SHOWN) + " |")
    print("|---|---|---|" + "---|" * len(SHOWN))
    for case in rev2_cases():
        judge = Judge.of(case_scene(case, args.width, args.height, judge=True))
        cells = []
        for variant in SHOWN:
            _, result, hits = render_variant(renderer, case, variant, args.width, args.height)
            m = measure(result.image, hits, judge)
            keep = m.passes(case.hit_miss_bound) or variant == "naive fp32"
            cells.append(cell(m) if keep else f"**{cell(m)}**")
        row = f"| {case.name} | {md(case.title)} | {judge.excluded.mean():.1%} | "
        print(row + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
