"""A float64 numpy reference renderer of the scene document (``shared/spec/scene.md``).

Written from the spec alone, independently of the OpenCL kernel, to judge it
in the tests.  It favours being obviously correct over being fast: every
primitive is intersected in a Python loop, vectorised over a chunk of rays
(at most :data:`CHUNK_RAYS` at a time, to bound memory), always in float64
whatever ``render.precision`` says.

Public API::

    render_reference(scene) -> float64 (height, width, 3), linear, unclamped
    primary_hits(scene)     -> int32 (height, width), primitive index or -1

Choices where the spec is silent (documented here once):

* Primitives are numbered in flattening order: objects in document order, a
  mesh expanding to its non-degenerate faces (``Mesh.triangles()``) in face
  order.  On an exact tie in t the lower index wins.
* Self-intersection is avoided by identity, never by an epsilon: a secondary
  ray carries the index of the primitive it left.  It never hits that plane
  or triangle again; for a sphere, if the ray leaves on the outside
  (d · outward normal at the origin >= 0, a tangent ray counting as outside)
  it cannot hit that sphere, otherwise it can only hit the far root (the
  larger t).
* Triangles use Möller–Trumbore with closed edges (u >= 0, v >= 0,
  u + v <= 1); a ray parallel to a plane or triangle (det == 0) misses it.
* Shadow rays towards a point light count a hit only if
  0 < t < (1 - 1e-4) · |light - P| (pbrt's ShadowEpsilon); towards a
  directional light any hit with t > 0 counts.
* A point light exactly at the hit point (|light - P| == 0) adds nothing
  (its L is undefined); no NaN is produced.
* Revision 2: a transformed triangle or mesh is its transformed vertices
  (``world_vertices()``, ``triangle_array()``); a transformed sphere is
  intersected in object space (the ray mapped by the inverse affine map,
  the same t), its normal (M⁻¹)ᵀ n.  A mesh with ``normals`` shades with the
  interpolated normal of scene.md (barycentrics recomputed by the same
  Möller–Trumbore formula as the hit); a zero interpolated normal falls back
  to the geometric one.  File and asset meshes must be resolved first
  (``kernels.meshresolve.resolve_meshes``).
* The reflected direction ``d - 2 (d·N) N`` is used as given (not
  renormalised; in float64 it is unit to rounding).  Reflection stops when
  depth reaches ``max_depth`` or the surface's k_r is 0.
"""

from __future__ import annotations

import numpy as np

from kernels.scene import DirectionalLight, Mesh, Plane, PointLight, Scene, Sphere, Triangle

__all__ = ["CHUNK_RAYS", "SHADOW_EPSILON", "primary_hits", "render_reference"]

CHUNK_RAYS = 262144
"""The most rays traced at once."""

SHADOW_EPSILON = 1e-4
"""A point-light shadow hit counts only if t < (1 - SHADOW_EPSILON) · distance."""

_SPHERE, _PLANE, _TRIANGLE, _ELLIPSOID = 0, 1, 2, 3


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", a, b)


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


class _Primitives:
    """The scene's objects flattened into spheres, planes and triangles."""

    def __init__(self, scene: Scene):
        # One entry per primitive: (kind, geometry tuple of float64 arrays, material name).
        self.items: list[tuple[int, tuple[np.ndarray, ...], str]] = []
        for obj in scene.objects:
            if isinstance(obj, Sphere):
                kind, geom = _sphere(obj)
                self.items.append((kind, geom, obj.material))
            elif isinstance(obj, Plane):
                geom = (np.array(obj.point, np.float64), np.array(obj.normal, np.float64))
                self.items.append((_PLANE, geom, obj.material))
            elif isinstance(obj, Triangle):
                self.items.append((_TRIANGLE, _tri(obj.world_vertices()), obj.material))
            elif isinstance(obj, Mesh):
                tris, normals = obj.triangle_array(), obj.normal_array()
                for k in range(len(tris)):
                    corner = None if normals is None else normals[k]
                    self.items.append((_TRIANGLE, _tri(tris[k], corner), obj.material))
            else:  # pragma: no cover - the scene model admits no other type
                raise TypeError(f"unknown object {obj!r}")
        mats = [scene.material(name) for _, _, name in self.items]
        n = len(mats)
        self.ka = np.array([m.ambient for m in mats], np.float64).reshape(n, 3)
        self.kd = np.array([m.diffuse for m in mats], np.float64).reshape(n, 3)
        self.ks = np.array([m.specular for m in mats], np.float64).reshape(n, 3)
        self.shininess = np.array([m.shininess for m in mats], np.float64).reshape(n)
        self.kr = np.array([m.reflectivity for m in mats], np.float64).reshape(n)

    # -- intersection -------------------------------------------------------

    def nearest(
        self, o: np.ndarray, d: np.ndarray, leaving: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit with t > 0 of each ray: (t, index); (inf, -1) for a miss.

        ``leaving[i]`` is the primitive ray i starts on (-1 for none).
        """
        best_t = np.full(len(o), np.inf)
        best_i = np.full(len(o), -1, np.int32)
        for index, (kind, geom, _) in enumerate(self.items):
            own = leaving == index
            if kind == _SPHERE:
                t = _sphere_t(o, d, own, *geom)
            elif kind == _ELLIPSOID:
                t = _ellipsoid_t(o, d, own, *geom)
            elif kind == _PLANE:
                t = _plane_t(o, d, *geom)
                t[own] = np.inf
            else:
                t = _triangle_t(o, d, *geom)
                t[own] = np.inf
            closer = t < best_t
            best_t[closer] = t[closer]
            best_i[closer] = index
        return best_t, best_i

    def normals(self, o, d, p, index) -> tuple[np.ndarray, np.ndarray]:
        """(Ng, Ns) at hit points p of rays (o, d) on primitives ``index``.

        Ng is the unit geometric normal turned to face the ray (Ng · d <= 0);
        Ns the shading normal: Ng, or on a mesh with vertex normals the
        interpolated one (scene.md, Revision 2), turned to Ng's side.
        """
        ng = np.empty_like(p)
        ns = None
        for prim in np.unique(index):
            sel = index == prim
            kind, geom, _ = self.items[prim]
            if kind == _SPHERE:
                ng[sel] = _normalize(p[sel] - geom[0])
            elif kind == _ELLIPSOID:
                center, _, minv, shift = geom
                local = (p[sel] - shift) @ minv.T - center  # the object-space normal
                ng[sel] = _normalize(local @ minv)  # (M⁻¹)ᵀ n, as a row vector
            elif kind == _PLANE:
                ng[sel] = geom[1] / np.linalg.norm(geom[1])
            else:
                ng[sel] = geom[3] / np.linalg.norm(geom[3])
            if kind == _TRIANGLE and geom[4] is not None:
                if ns is None:
                    ns = np.full_like(p, np.nan)
                ns[sel] = _interpolated(o[sel], d[sel], geom)
        ng = np.where((_dot(ng, d) > 0)[:, None], -ng, ng)
        if ns is None:
            return ng, ng
        smooth = ~np.isnan(ns[:, 0])
        ns = np.where(smooth[:, None], ns, ng)
        ns = np.where((_dot(ns, ng) < 0)[:, None], -ns, ns)
        return ng, ns


def _interpolated(o, d, geom) -> np.ndarray:
    """normalize(b0 n_a + b1 n_b + b2 n_c) at the Möller–Trumbore (u, v) of each ray; Ng where 0.

    The rays are those that hit this triangle, so u, v are recomputed exactly
    as the intersection computed them.
    """
    v0, e1, e2, n, corner = geom
    pvec = np.cross(d, e2)
    inv = 1.0 / (pvec @ e1)
    s = o - v0
    u = _dot(s, pvec) * inv
    v = _dot(d, np.cross(s, e1)) * inv
    mix = (1 - u - v)[:, None] * corner[0] + u[:, None] * corner[1] + v[:, None] * corner[2]
    length = np.linalg.norm(mix, axis=-1, keepdims=True)
    flat = length[:, 0] == 0
    with np.errstate(invalid="ignore", divide="ignore"):
        out = mix / length
    out[flat] = n / np.linalg.norm(n)  # zero interpolated normal: the geometric one
    return out


def _sphere(obj: Sphere):
    center, radius = np.array(obj.center, np.float64), np.float64(obj.radius)
    if obj.transform is None:
        return _SPHERE, (center, radius)
    a = np.array(obj.transform, np.float64)
    # The ellipsoid is {M x + t : |x - c| = r}: a ray is mapped back by the inverse.
    return _ELLIPSOID, (center, radius, np.linalg.inv(a[:, :3]), a[:, 3])


def _ellipsoid_t(o, d, own, center, radius, minv, shift):
    """The sphere test on the ray mapped to object space: t is the same parameter there.

    The object-space direction is not unit; _sphere_t uses a = d·d.  Its
    "leaves on the outside" test f'·d' >= 0 has the sign of d · (M⁻¹)ᵀ f', the
    world outward normal, so self-exclusion is unchanged.
    """
    return _sphere_t((o - shift) @ minv.T, d @ minv.T, own, center, radius)


def _tri(vs, corner_normals=None) -> tuple:
    """(v0, e1, e2, geometric normal, unit corner normals (3, 3) or None)."""
    v0, v1, v2 = (np.array(v, np.float64) for v in vs)
    e1, e2 = v1 - v0, v2 - v0
    return v0, e1, e2, np.cross(e1, e2), corner_normals


def _sphere_t(o, d, own, center, radius):
    """Ray–sphere in the stable form (Ray Tracing Gems ch. 7), inf where no hit."""
    f = o - center
    a = _dot(d, d)
    b = -_dot(f, d)
    delta = radius * radius - np.sum((f + (b / a)[:, None] * d) ** 2, axis=-1)
    c = _dot(f, f) - radius * radius
    hit = delta >= 0
    with np.errstate(invalid="ignore", divide="ignore"):
        q = b + np.where(b >= 0, 1.0, -1.0) * np.sqrt(np.where(hit, a * delta, 0.0))
        t0 = c / q
        t1 = q / a
    near = np.fmin(t0, t1)  # fmin/fmax ignore a NaN from 0/0 (origin on the sphere, tangent)
    far = np.fmax(t0, t1)
    t = np.where(near > 0, near, np.where(far > 0, far, np.inf))
    if own.any():
        # A ray leaving this sphere: outside -> no hit; inside -> far root only.
        outside = _dot(f[own], d[own]) >= 0
        t_own = np.where(far[own] > 0, far[own], np.inf)
        t_own[outside] = np.inf
        t[own] = t_own
    t[~hit] = np.inf
    return t


def _plane_t(o, d, point, normal):
    denom = _dot(d, normal)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = _dot(point - o, normal) / denom
    return np.where((denom != 0) & (t > 0), t, np.inf)


def _triangle_t(o, d, v0, e1, e2, _n, _corner):
    """Möller–Trumbore, two-sided, closed edges."""
    pvec = np.cross(d, e2)
    det = pvec @ e1
    ok = det != 0
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = 1.0 / det
        s = o - v0
        u = _dot(s, pvec) * inv
        qvec = np.cross(s, e1)
        v = _dot(d, qvec) * inv
        t = (qvec @ e2) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return np.where(hit, t, np.inf)


# -- camera -------------------------------------------------------------------


def _camera_rays(scene: Scene, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Origins and unit directions through image positions (px, py) (x right, y down)."""
    cam = scene.camera
    pos = np.array(cam.position, np.float64)
    forward = _normalize(np.array(cam.look_at, np.float64) - pos)
    right = _normalize(np.cross(forward, np.array(cam.up, np.float64)))
    true_up = np.cross(right, forward)
    h = np.tan(np.radians(np.float64(cam.fov_y)) / 2)
    aspect = np.float64(cam.width) / np.float64(cam.height)
    sx = (2 * px / cam.width - 1) * h * aspect
    sy = (1 - 2 * py / cam.height) * h
    d = _normalize(forward + sx[:, None] * right + sy[:, None] * true_up)
    return np.broadcast_to(pos, d.shape).copy(), d


# -- shading and tracing ------------------------------------------------------


class _Tracer:
    def __init__(self, scene: Scene):
        self.scene = scene
        self.prims = _Primitives(scene)
        self.ambient = np.array(scene.ambient_light, np.float64)
        self.background = np.array(scene.background, np.float64)
        self.lights = []
        for light in scene.lights:
            power = np.array(light.color, np.float64) * np.float64(light.intensity)
            if isinstance(light, PointLight):
                self.lights.append(("point", np.array(light.position, np.float64), power))
            elif isinstance(light, DirectionalLight):
                to_light = -_normalize(np.array(light.direction, np.float64))
                self.lights.append(("directional", to_light, power))
            else:  # pragma: no cover
                raise TypeError(f"unknown light {light!r}")

    def local(self, p, n, d, index) -> np.ndarray:
        """Phong ``local`` colour at hit points p with shading normals n, ray directions d."""
        prims = self.prims
        color = self.ambient * prims.ka[index]
        kd, ks, shin = prims.kd[index], prims.ks[index], prims.shininess[index]
        view = -d
        for kind, value, power in self.lights:
            if kind == "point":
                to_light = value - p
                dist = np.linalg.norm(to_light, axis=-1)
                at_p = dist == 0  # a light exactly at P adds nothing
                with np.errstate(invalid="ignore", divide="ignore"):
                    l_dir = to_light / dist[:, None]
                l_dir[at_p] = 0.0
            else:
                dist = np.full(len(p), np.inf)
                at_p = np.zeros(len(p), bool)
                l_dir = np.broadcast_to(value, p.shape).copy()
            n_dot_l = _dot(n, l_dir)
            lit = (n_dot_l > 0) & ~at_p
            if self.scene.render.shadows and lit.any():
                sel = np.flatnonzero(lit)
                t, _ = prims.nearest(p[sel], l_dir[sel], index[sel])
                if kind == "point":
                    blocked = t < (1 - SHADOW_EPSILON) * dist[sel]
                else:
                    blocked = np.isfinite(t)
                lit[sel[blocked]] = False
            r = 2 * n_dot_l[:, None] * n - l_dir
            r_dot_v = np.maximum(0.0, _dot(r, view))
            spec = r_dot_v[:, None] ** shin[:, None]  # 0.0 ** 0 == 1
            term = power * (kd * np.maximum(0.0, n_dot_l)[:, None] + ks * spec)
            color = color + np.where(lit[:, None], term, 0.0)
        return color

    def trace(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Colours of camera rays (o, d), reflections followed iteratively."""
        max_depth = self.scene.render.max_depth
        color = np.zeros_like(o)
        weight = np.ones(len(o))
        leaving = np.full(len(o), -1, np.int32)
        alive = np.arange(len(o))
        for depth in range(max_depth + 1):
            t, index = self.prims.nearest(o, d, leaving)
            miss = index < 0
            color[alive[miss]] += weight[miss, None] * self.background
            hit = ~miss
            o, d, t, index, weight, alive = (
                o[hit],
                d[hit],
                t[hit],
                index[hit],
                weight[hit],
                alive[hit],
            )
            if len(alive) == 0:
                break
            p = o + t[:, None] * d
            _, n = self.prims.normals(o, d, p, index)  # shading and mirror use Ns
            color[alive] += weight[:, None] * self.local(p, n, d, index)
            kr = self.prims.kr[index]
            go = kr > 0
            if depth == max_depth or not go.any():
                break
            d = d[go] - 2 * _dot(d[go], n[go])[:, None] * n[go]
            o, leaving, weight, alive = p[go], index[go], weight[go] * kr[go], alive[go]
        return color


# -- public API ---------------------------------------------------------------


def render_reference(scene: Scene) -> np.ndarray:
    """The float64 image (height, width, 3), linear and unclamped.

    Each pixel is the plain mean of its k × k regular-grid samples.
    ``render.precision`` is ignored: the reference is always float64.
    """
    width, height = scene.camera.width, scene.camera.height
    k = scene.render.grid
    tracer = _Tracer(scene)
    offsets = (np.arange(k, dtype=np.float64) + 0.5) / k
    # Sample s of a pixel: sy = offsets[s // k], sx = offsets[s % k].
    sub_x = np.tile(offsets, k)
    sub_y = np.repeat(offsets, k)
    npix = width * height
    pixels_per_chunk = max(1, CHUNK_RAYS // (k * k))
    image = np.empty((npix, 3), np.float64)
    for start in range(0, npix, pixels_per_chunk):
        pix = np.arange(start, min(start + pixels_per_chunk, npix))
        x = (pix % width).astype(np.float64)
        y = (pix // width).astype(np.float64)
        px = (x[:, None] + sub_x[None, :]).ravel()
        py = (y[:, None] + sub_y[None, :]).ravel()
        o, d = _camera_rays(scene, px, py)
        samples = tracer.trace(o, d).reshape(len(pix), k * k, 3)
        image[pix] = samples.mean(axis=1)
    return image.reshape(height, width, 3)


def primary_hits(scene: Scene) -> np.ndarray:
    """Index of the primitive hit by the ray through each pixel centre, -1 for a miss.

    Primitives are numbered in flattening order (objects in document order, a
    mesh expanding to its non-degenerate triangles).
    """
    width, height = scene.camera.width, scene.camera.height
    prims = _Primitives(scene)
    npix = width * height
    out = np.empty(npix, np.int32)
    for start in range(0, npix, CHUNK_RAYS):
        pix = np.arange(start, min(start + CHUNK_RAYS, npix))
        px = (pix % width).astype(np.float64) + 0.5
        py = (pix // width).astype(np.float64) + 0.5
        o, d = _camera_rays(scene, px, py)
        _, index = prims.nearest(o, d, np.full(len(pix), -1, np.int32))
        out[pix] = index
    return out.reshape(height, width)
