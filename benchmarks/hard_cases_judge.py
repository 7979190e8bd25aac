"""The judge's side of the hard cases: what the float64 reference says of each pixel.

:func:`path_signature` labels each pixel by the path its centre ray takes in the
reference; :func:`excluded_mask` leaves out the pixels at the borders between
labels (silhouettes, shadow and highlight edges, where a sub-ulp difference
flips a pixel); :func:`measure` compares a kernel image with the reference on
the rest. The cases themselves are :mod:`benchmarks.hard_cases`.

Metrics (measure), all against the reference:

``hit_miss``
    share of all pixels whose pixel-centre ray hits something in one image
    and nothing in the other (``Renderer.primary_hits`` against
    ``kernels.reference.primary_hits``).
``beyond``
    share of the *counted* pixels with a channel error above 2/255.
``max_err``
    the largest channel error over the counted pixels.
``nans``
    pixels with a NaN or an infinity in any channel (over all pixels).

Errors are taken on display values, ``clamp(v, 0, 1)``: what an 8-bit image
stores (a highlight at 5.0 against 4.9 is the same white).

A pixel is *excluded* (not counted) when its 3 x 3 neighbourhood holds more
than one *path signature* in the reference.  The signature of a pixel is what
its pixel-centre ray meets in the float64 reference, bounce by bounce up to
``max_depth``: the surface hit (a primitive; the coplanar faces of one mesh
count as one surface) or the miss and, for every light, whether
that light adds to the colour there (N·L > 0 and, with shadows, unoccluded).
So silhouettes, shadow edges, terminators (Phong's specular term jumps there)
and the silhouettes and shadow edges seen in mirrors are excluded, where one
float32 ulp can decide a ray; everything inside a region that the reference
says is smooth counts, so self-shadowing ("acne"), a wrong highlight or a
lost reflection is counted wherever it happens.  The mask comes from the
reference alone, never from the image being judged (it reuses the
reference's own geometry helpers, so that it decides every ray as the
reference does).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from benchmarks.hard_case_scenes import _unit
from benchmarks.hard_cases import BEYOND_BOUND, LSB, VARIANTS, HardCase, case_scene
from kernels.reference import SHADOW_EPSILON, _camera_rays, _dot, _Primitives, primary_hits
from kernels.render import scene_features
from kernels.scene import DirectionalLight, Scene


def _surface_keys(scene: Scene, prims: _Primitives) -> np.ndarray:
    """A label per primitive: the faces of one mesh that lie in one plane share one.

    A mesh with vertex normals is one surface: its shading is continuous across edges.

    So the edges inside a flat run of mesh faces (a wall split into slivers)
    are not taken for silhouettes, and a crack between two slivers counts.
    """
    keys: list[tuple] = []
    for i, obj in enumerate(scene.objects):
        count = len(obj.triangle_array()) if obj.type == "mesh" else 1
        # A mesh with vertex normals shades continuously across its edges: one surface
        smooth = obj.type == "mesh" and obj.arrays.normals is not None
        for _ in range(count):
            kind, geom, _ = prims.items[len(keys)]
            if smooth:
                keys.append((i,))
            elif obj.type == "mesh":
                n = geom[3] / np.linalg.norm(geom[3])
                n = n if (n[np.argmax(np.abs(n))] > 0) else -n  # one side for both facings
                offset = float(np.dot(n, geom[0]))
                keys.append((i, *np.round(n, 9), round(offset, 9)))
            else:
                keys.append((i, len(keys)))
    table = {k: j for j, k in enumerate(dict.fromkeys(keys))}
    return np.array([table[k] for k in keys], np.int64)


def path_signature(scene: Scene) -> np.ndarray:
    """int (height, width): a label of what each pixel-centre ray meets in the reference.

    Two pixels get the same label iff their rays hit the same surfaces (a
    primitive; coplanar faces of one mesh count as one), bounce by bounce, with the same set of lights contributing at each hit (N·L > 0
    and, with shadows, not occluded), as the float64 reference decides them.
    """
    cam = scene.camera
    width, height = cam.width, cam.height
    prims = _Primitives(scene)
    pix = np.arange(width * height)
    o, d = _camera_rays(scene, pix % width + 0.5, pix // width + 0.5)
    lights = []
    for light in scene.lights:
        if isinstance(light, DirectionalLight):
            lights.append((False, -_unit(light.direction)))
        else:
            lights.append((True, np.asarray(light.position, dtype=np.float64)))
    surface = _surface_keys(scene, prims)
    columns = []
    alive = np.arange(len(pix))
    leaving = np.full(len(pix), -1, np.int32)
    for _depth in range(scene.render.max_depth + 1):
        t, index = prims.nearest(o, d, leaving)
        col = np.full(len(pix), -2, np.int64)  # -2: the path ended earlier
        col[alive] = np.where(index >= 0, surface[index], -1)
        columns.append(col)
        hit = index >= 0
        o, d, t, index, alive = o[hit], d[hit], t[hit], index[hit], alive[hit]
        if len(alive) == 0:
            break
        p = o + t[:, None] * d
        _, n = prims.normals(o, d, p, index)  # the shading normal, facing the ray
        for is_point, value in lights:
            bits = np.zeros(len(pix), np.int64)
            bits[alive] = _lit(prims, p, n, index, is_point, value, scene.render.shadows)
            columns.append(bits)
        kr = prims.kr[index]
        go = kr > 0
        d = d[go] - 2 * _dot(d[go], n[go])[:, None] * n[go]
        o, leaving, alive = p[go], index[go], alive[go]
        if len(alive) == 0:
            break
    table = np.stack(columns, axis=1)
    _, labels = np.unique(table, axis=0, return_inverse=True)
    return labels.reshape(height, width)


def _lit(prims, p, n, index, is_point: bool, value, shadows: bool) -> np.ndarray:
    """bool per hit point: does this light contribute there (N·L > 0, not occluded)?"""
    if is_point:
        to_light = value - p
        dist = np.linalg.norm(to_light, axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            l_dir = to_light / dist[:, None]
        l_dir[dist == 0] = 0.0
    else:
        dist = np.full(len(p), np.inf)
        l_dir = np.broadcast_to(value, p.shape).copy()
    lit = (_dot(n, l_dir) > 0) & (dist > 0)
    if shadows and lit.any():
        sel = np.flatnonzero(lit)
        ts, _ = prims.nearest(p[sel], l_dir[sel], index[sel])
        blocked = ts < (1 - SHADOW_EPSILON) * dist[sel] if is_point else np.isfinite(ts)
        lit[sel[blocked]] = False
    return lit


def excluded_mask(labels: np.ndarray) -> np.ndarray:
    """bool (height, width): pixels whose 3 x 3 neighbourhood holds more than one label."""
    padded = np.pad(labels, 1, mode="edge")
    h, w = labels.shape
    mask = np.zeros(labels.shape, bool)
    for dy in range(3):
        for dx in range(3):
            mask |= padded[dy : dy + h, dx : dx + w] != labels
    return mask


# ---------------------------------------------------------------------------
# Measuring a kernel variant


@dataclass
class Metrics:
    hit_miss: float  # share of all pixels; nan where not measured
    beyond: float  # share of counted pixels beyond 2/255
    max_err: float  # over counted pixels, display values
    nans: int  # pixels with a NaN or Inf
    excluded: float  # share of pixels not counted
    seconds: float = float("nan")

    def passes(self, hit_miss_bound: float) -> bool:
        return (
            self.nans == 0
            and self.beyond <= BEYOND_BOUND
            and not self.hit_miss > hit_miss_bound  # nan (not measured) passes
        )


@dataclass
class Judge:
    """What the reference says about a scene, computed once per scene."""

    image: np.ndarray  # float64 (h, w, 3)
    hits: np.ndarray  # int32 (h, w)
    excluded: np.ndarray  # bool (h, w)

    @classmethod
    def of(cls, scene: Scene) -> Judge:
        from kernels.reference import render_reference

        return cls(
            render_reference(scene), primary_hits(scene), excluded_mask(path_signature(scene))
        )


def render_variant(renderer, case: HardCase | str, variant: str, width: int, height: int):
    """(scene, RenderResult, primary hits or None) of ``case`` in ``variant``."""
    v = VARIANTS[variant]
    scene = case_scene(case, width, height, v["precision"])
    features = None
    if not v.get("packet", True):
        features = dataclasses.replace(scene_features(scene, robust=v["robust"]), packet=False)
    result = renderer.render(
        scene, robust=v["robust"], extra_options=v["extra_options"], features=features
    )
    hits = None
    if not v["extra_options"]:
        hits = renderer.primary_hits(scene, robust=v["robust"], features=features)
    return scene, result, hits


def measure(image: np.ndarray, hits: np.ndarray | None, judge: Judge) -> Metrics:
    """Metrics of a kernel image (and its primary hits) against the reference."""
    bad = ~np.isfinite(image).all(axis=2)
    shown = np.clip(np.nan_to_num(image.astype(np.float64), nan=0.0), 0, 1)
    err = np.abs(shown - np.clip(judge.image, 0, 1)).max(axis=2)
    err[bad] = 1.0
    counted = ~judge.excluded
    beyond = float((err[counted] > 2 * LSB).mean()) if counted.any() else 0.0
    max_err = float(err[counted].max()) if counted.any() else 0.0
    hm = float("nan") if hits is None else float(((hits >= 0) != (judge.hits >= 0)).mean())
    return Metrics(hm, beyond, max_err, int(bad.sum()), float(judge.excluded.mean()))
