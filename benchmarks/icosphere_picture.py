"""How a smooth icosphere of level 8 differs from the analytic sphere: the picture.

    python -m benchmarks.meshes --picture       # or python -m benchmarks.icosphere_picture

Renders the unit icosphere of 8 subdivisions (1 310 720 triangles, its exact
unit vertex normals, so Ns is interpolated across each facet) and the
analytic unit sphere with the same camera, light and material, in fp64 and
fp32, at 512×512 and through a zoomed camera (fov 1.2°, facets some 20
pixels wide) aimed at the highlight.  Writes ``docs/img/icosphere-vs-sphere.png``
(the two images and their difference, amplified) and prints the max and RMS
of the difference on the silhouette (pixels within one pixel of either
outline) and inside it, and inside by where the pixel falls in its facet
(its smallest barycentric coordinate: 0 on an edge, 1/3 at the centroid).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from benchmarks import mesh_models as mm
from kernels.reference import _camera_rays
from kernels.scene import parse_scene

ROOT = Path(__file__).resolve().parents[1]
LEVEL, SIZE = 8, 512
LIGHT = [3, 4, 5]
WIDE = {"position": [0, 0, 3.2], "look_at": [0, 0, 0], "fov_y": 45}


def _zoom_camera() -> dict:
    """Aimed at the highlight (the half vector of the light and the eye), from 2.2 units."""
    eye, light = np.array(WIDE["position"], float), np.array(LIGHT, float)
    h = eye / np.linalg.norm(eye) + light / np.linalg.norm(light)
    p = h / np.linalg.norm(h)
    return {"position": (p * 3.2).tolist(), "look_at": p.tolist(), "fov_y": 1.2}


def _doc(obj: dict, camera: dict, precision: str, size: int) -> dict:
    return {
        "version": 1,
        "camera": {**camera, "width": size, "height": size},
        "lights": [{"type": "point", "position": LIGHT}],
        "objects": [{**obj, "material": "brass"}],
        "render": {"samples_per_pixel": 1, "max_depth": 0, "shadows": False,
                   "precision": precision},
    }  # fmt: skip


def _min_barycentric(scene, ids: np.ndarray) -> np.ndarray:
    """Smallest barycentric coordinate of each pixel centre's hit in its facet (NaN: none)."""
    cam = scene.camera
    pix = np.arange(cam.width * cam.height)
    o, d = _camera_rays(scene, pix % cam.width + 0.5, pix // cam.width + 0.5)
    ids = ids.ravel()
    out = np.full(len(ids), np.nan)
    hit = ids >= 0
    tri = scene.objects[0].triangle_array()[ids[hit]]
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d[hit], e2)
    inv = 1 / np.einsum("ij,ij->i", e1, p)
    s = o[hit] - v0
    u = np.einsum("ij,ij->i", s, p) * inv
    v = np.einsum("ij,ij->i", d[hit], np.cross(s, e1)) * inv
    out[hit] = np.minimum(np.minimum(u, v), 1 - u - v)
    return out.reshape(cam.height, cam.width)


def _outline(mask: np.ndarray) -> np.ndarray:
    """Pixels within one pixel (8-neighbourhood) of a change of ``mask``."""
    pad = np.pad(mask, 1, mode="edge")
    near = np.zeros_like(mask)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near |= pad[1 + dy : 1 + dy + mask.shape[0], 1 + dx : 1 + dx + mask.shape[1]] != mask
    return near


def compare(renderer, camera: dict, precision: str, level=LEVEL, size=SIZE) -> dict:
    """The two images, their difference and its statistics by region."""
    ico = mm.icosphere(level, smooth=True)
    mesh = {"type": "mesh", "vertices": ico.vertices, "faces": ico.faces, "normals": ico.normals}
    sphere = {"type": "sphere", "center": [0, 0, 0], "radius": 1}
    s_mesh = parse_scene(_doc(mesh, camera, precision, size))
    s_sphere = parse_scene(_doc(sphere, camera, precision, size))
    a, b = renderer.render(s_mesh).image, renderer.render(s_sphere).image
    ids_mesh, ids_sphere = renderer.primary_hits(s_mesh), renderer.primary_hits(s_sphere)
    diff = np.abs(a.astype(np.float64) - b).max(axis=2)
    silhouette = (
        _outline(ids_mesh >= 0) | _outline(ids_sphere >= 0) | ((ids_mesh >= 0) != (ids_sphere >= 0))
    )
    inside = (ids_mesh >= 0) & (ids_sphere >= 0) & ~silhouette
    bary = _min_barycentric(s_mesh, ids_mesh)
    regions = {
        "silhouette": silhouette,
        "inside": inside,
        "inside, facet edge (min barycentric < 0.05)": inside & (bary < 0.05),
        "inside, facet middle (0.05–0.2)": inside & (bary >= 0.05) & (bary < 0.2),
        "inside, facet centre (≥ 0.2)": inside & (bary >= 0.2),
    }
    stats = {}
    for name, sel in regions.items():
        vals = diff[sel]
        stats[name] = (int(sel.sum()), float(vals.max()) if vals.size else 0.0,
                       float(np.sqrt(np.mean(vals**2))) if vals.size else 0.0)  # fmt: skip
    worst = np.unravel_index(np.argmax(diff), diff.shape)
    return {"mesh": a, "sphere": b, "diff": diff, "stats": stats, "worst": worst,
            "worst_region": "silhouette" if silhouette[worst] else "inside",
            "beyond": float(np.mean(diff > 2 / 255)),
            "back_faces": _back_faces(s_mesh, ids_mesh)}  # fmt: skip


def _back_faces(scene, ids: np.ndarray) -> int:
    """Camera rays whose first hit is a facet facing away from the camera.

    The icosphere is closed and wound outwards, so a camera outside it sees only
    front faces: a back face means the ray went through the near side, between
    its facets (a crack at a shared edge or vertex).
    """
    tri = scene.objects[0].triangle_array()[ids[ids >= 0]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    eye = np.asarray(scene.camera.position, np.float64)
    return int(np.sum(np.einsum("ij,ij->i", n, tri.mean(axis=1) - eye) > 0))


def figure(wide: dict, zoom: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(10.5, 7.4), dpi=100)
    for row, (label, r) in enumerate(
        (("512×512, fov 45°", wide), ("zoom on the highlight, fov 1.2°", zoom))
    ):
        scale = max(r["diff"].max(), 1e-12)
        panels = (
            (np.clip(r["mesh"], 0, 1), f"icosphere level {LEVEL}, smooth ({label})"),
            (np.clip(r["sphere"], 0, 1), "analytic sphere"),
            (np.sqrt(r["diff"] / scale), f"√(|difference| ÷ {scale:.2g}), max channel"),
        )
        for ax, (img, title) in zip(axes[row], panels, strict=True):
            ax.imshow(img, cmap="magma" if img.ndim == 2 else None, vmin=0, vmax=1)
            ax.set_title(title, fontsize=8)
            ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def table(results: dict) -> list[str]:
    out = ["| view | precision | region | pixels | max | RMS |", "|---|---|---|---|---|---|"]
    for (view, precision), r in results.items():
        for region, (n, mx, rms) in r["stats"].items():
            out.append(f"| {view} | {precision} | {region} | {n} | {mx:.2e} ({mx * 255:.2f}/255) "
                       f"| {rms:.2e} |")  # fmt: skip
        y, x = r["worst"]
        out.append(f"| {view} | {precision} | largest at pixel (x {x}, y {y}): "
                   f"{r['worst_region']}; {r['beyond']:.4%} of pixels beyond 2/255; "
                   f"{r['back_faces']} rays hit a back face | | | |")  # fmt: skip
    return out


def main(argv=None) -> int:
    from kernels.render import Renderer

    renderer = Renderer()
    results = {}
    for view, camera in (("wide", WIDE), ("zoom", _zoom_camera())):
        for precision in ("fp64", "fp32"):
            results[(view, precision)] = compare(renderer, camera, precision)
    path = figure(results[("wide", "fp64")], results[("zoom", "fp64")],
                  ROOT / "docs" / "img" / "icosphere-vs-sphere.png")  # fmt: skip
    print("\n".join(table(results)))
    print(f"\npicture: {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
