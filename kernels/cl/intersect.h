/* intersect.h: the intersectors, the BVH walk and the nearest/any-hit query,
 * over LANES rays at once (lanes.h).
 *
 * Scene data arrive as flat arrays built by kernels/render.py, in
 * camera-relative coordinates for the robust variant:
 *   spheres    real4 (centre.xyz, radius), in BVH leaf order
 *   planes     real4 (point.xyz, 0), real4 (unit normal, 0)
 *   triangles  real4 (v0, n.x), real4 (e1 = v1 - v0, n.y), real4 (e2 = v2 - v0, n.z),
 *              in BVH leaf order, n the unit geometric normal cross(e1, e2)
 *   ellipsoids real4 (row i of A^-1, b_i) for i = 0, 1, 2: the ellipsoid
 *              {A u + b : |u| = 1}, in BVH leaf order
 *   triangle_normals  (HAS_NORMALS) real4 (unit normal at v0, v1, v2; w 1) per
 *              triangle in the triangles' order, w 0 for a flat face; none
 *              at all (n_normals 0) when no triangle has them
 *   shape_triangles, shape_normals, shape_box, shape_link  (HAS_INSTANCES)
 *              the shared shapes' triangles in object space as above, each
 *              shape's BVH in the shared arrays (links already offset)
 *   instances  real4 (row i of A^-1, b_i) for i = 0, 1, 2 per instance, the
 *              map world -> object u = A^-1 (p - b); instance_info int4 (root
 *              node, material, first triangle, count); instance_box/_link
 *              the top-level BVH over the instances' world boxes
 *   *_box      real4 lo, real4 hi per BVH node (rounded outwards)
 *   *_link     int2 per node, root first: leaf (first primitive, count > 0);
 *              interior (left child, -right child)
 * A BRUTE_FORCE build gets the primitives in document order and no BVH.
 */
#ifndef BRASS_INTERSECT_H
#define BRASS_INTERSECT_H

#include "lanes.h"
#include "params.h"

#define BVH_STACK 64

#if BRASS_FP64
#define SLAB_WIDEN (1.0 + 1e-14)
#else
#define SLAB_WIDEN (1.0f + 1e-6f)
#endif

typedef struct {
    GEOMETRY_FIELDS
} Geometry;

/* Nearest hit per lane.  NOTE: a lane with t <= 0 is inactive: every
 * candidate t > T_MIN fails t < hit.t there. */
typedef struct {
    realv t;
    intv kind;
    intv index;
    intv mat;             // material of the primitive hit
    realv gx, gy, gz, gw;  // sphere: centre, radius; plane, triangle: unit normal n, n.(a point);
                           // ellipsoid: outward normal (not unit), 0
#if HAS_NORMALS
    realv bu, bv;          // a triangle's barycentric (u, v) at the hit
#endif
#if HAS_INSTANCES
    intv inst;             // the instance of a shape's triangle (g*: in object space), or -1
#endif
} HitV;

/* No hit yet, for lanes with t_max > 0; the others are inactive. */
inline HitV no_hit(realv t_max) {
    HitV hit = {t_max, (intv)(KIND_NONE), (intv)(-1)};
    hit.mat = (intv)(0);
    hit.gx = hit.gy = hit.gz = hit.gw = SPLAT(0);
#if HAS_NORMALS
    hit.bu = hit.bv = SPLAT(0);
#endif
#if HAS_INSTANCES
    hit.inst = (intv)(-1);
#endif
    return hit;
}

/* Record a hit where ok: the primitive's identity, material and normal data.
 * NOTE: shadow queries never read mat and g*, so inlining drops their selects. */
inline void keep(HitV *hit, rmask ok, realv t, int kind, int i, int mat, real4 geo, int inst) {
    intv iok = IMASK(ok);
#if HAS_INSTANCES
    hit->inst = SEL(hit->inst, (intv)(inst), iok);
#endif
    hit->t = SEL(hit->t, t, ok);
    hit->kind = SEL(hit->kind, (intv)(kind), iok);
    hit->index = SEL(hit->index, (intv)(i), iok);
    hit->mat = SEL(hit->mat, (intv)(mat), iok);
    hit->gx = SEL(hit->gx, SPLAT(geo.x), ok);
    hit->gy = SEL(hit->gy, SPLAT(geo.y), ok);
    hit->gz = SEL(hit->gz, SPLAT(geo.z), ok);
    hit->gw = SEL(hit->gw, SPLAT(geo.w), ok);
}

/* The primitive each lane's ray leaves: it may not hit that primitive again,
 * except a sphere left from its inside, whose far root it may still hit. */
typedef struct {
    intv kind;
    intv index;
    intv far_only;
#if HAS_INSTANCES
    intv inst;
#endif
} SkipV;

/* Nothing to skip (a camera ray). */
inline SkipV skip_nothing(void) {
    SkipV s = {(intv)(KIND_NONE), (intv)(-1), (intv)(0)};
#if HAS_INSTANCES
    s.inst = (intv)(-1);
#endif
    return s;
}

/* Skip the primitive of each lane's hit (far_only: left inwards, a closed surface). */
inline SkipV skip_hit(const HitV *hit, intv far_only) {
    SkipV s = {hit->kind, hit->index, far_only};
#if HAS_INSTANCES
    s.inst = hit->inst;
#endif
    return s;
}

/* The stable roots t0, t1 of |f + t d| = r (Ray Tracing Gems, ch. 7), for
 * the lanes where *valid (false where the ray misses); a = d.d, inv_a = 1 / a.
 * Returns 0 when no lane hits. */
inline int stable_roots(v3 f, v3 d, realv a, realv inv_a, real r, rmask *valid, realv *t0,
                        realv *t1) {
    // Compute the discriminant as r^2 - |f - (f.d / d.d) d|^2
    realv b = -v3_dot(f, d);
    v3 l = v3_mad(d, b * inv_a, f);
    realv disc = r * r - v3_dot(l, l);
    *valid = disc >= SPLAT(0);
    if (!ANY(*valid)) return 0;
    realv c = v3_dot(f, f) - r * r;
    // Take the root without cancellation first; sgn(0) must not be OpenCL's sign(0) = 0
    // (copysign never yields 0: a ray from the centre gets the roots -r, r)
    realv q = b + copysign(sqrt(a * fmax(disc, SPLAT(0))), b);
    *t0 = c / q;
    *t1 = q * inv_a;
    return 1;
}

/* The root a lane takes of a closed surface (sphere, ellipsoid) of `kind`
 * and index i, excluding the surface the ray leaves: from its inside only
 * the far root, from its outside nothing.  Returns the t, or -1. */
inline realv closed_root(realv t0, realv t1, rmask valid, int kind, int i, SkipV skip) {
    rmask only_far = (rmask)(0);
#if BRASS_ROBUST
    intv self = (skip.kind == kind) & (skip.index == i);
    only_far = RMASK(self & (skip.far_only != 0));
    valid &= NOT(RMASK(self & (skip.far_only == 0)));
#endif
    realv tn = fmin(t0, t1);
    realv tf = fmax(t0, t1);
    realv t = SEL(tn, tf, only_far | (tn <= SPLAT(T_MIN)));
    return SEL(SPLAT(-1), t, valid);
}

/* Intersect the rays with one sphere and keep the nearer hits; a = d.d and
 * inv_a = 1 / a are the caller's, shared by every sphere. */
inline void hit_sphere(HitV *hit, v3 o, v3 d, realv a, realv inv_a, real4 s, int i, int mat,
                       SkipV skip) {
    v3 f = v3_subs(o, s.xyz);
    real r = s.w;
#if BRASS_ROBUST
    rmask valid;
    realv t0, t1;
    if (!stable_roots(f, d, a, inv_a, r, &valid, &t0, &t1)) return;
    realv t = closed_root(t0, t1, valid, KIND_SPHERE, i, skip);
    rmask ok = (t > SPLAT(T_MIN)) & (t < hit->t);
    keep(hit, ok, t, KIND_SPHERE, i, mat, s, -1);
#else
    // Solve the textbook quadratic b^2 - 4ac, assuming |d| = 1
    realv b = R(2) * v3_dot(f, d);
    realv c = v3_dot(f, f) - r * r;
    realv disc = b * b - R(4) * c;
    rmask valid = disc >= SPLAT(0);
    if (!ANY(valid)) return;
    realv sq = sqrt(fmax(disc, SPLAT(0)));
    realv t0 = (-b - sq) * R(0.5);
    realv t1 = (-b + sq) * R(0.5);
    realv tn = fmin(t0, t1);
    realv tf = fmax(t0, t1);
    realv t = SEL(tn, tf, tn <= SPLAT(T_MIN));
    rmask ok = valid & (t > SPLAT(T_MIN)) & (t < hit->t);
    keep(hit, ok, t, KIND_SPHERE, i, mat, s, -1);
#endif
}

/* The rays mapped by u = A^-1 (p - b), rows r* = (row of A^-1, b_i): o' = A^-1 (o - b),
 * d' = A^-1 d (not unit), so that a point keeps its ray parameter t. */
inline void map_ray(real4 r0, real4 r1, real4 r2, v3 o, v3 d, v3 *oo, v3 *dd) {
    v3 f = v3_make(o.x - r0.w, o.y - r1.w, o.z - r2.w);
    *oo = v3_make(v3_dots(f, r0.xyz), v3_dots(f, r1.xyz), v3_dots(f, r2.xyz));
    *dd = v3_make(v3_dots(d, r0.xyz), v3_dots(d, r1.xyz), v3_dots(d, r2.xyz));
}

#if HAS_ELLIPSOIDS
/* Intersect the rays with one ellipsoid {A u + b : |u| = 1}, rows r* = (row
 * of A^-1, b_i): the ray mapped to u-space, o' = A^-1 (o - b), d' = A^-1 d,
 * meets the unit sphere at the same t.  The hit keeps the outward normal
 * (A^-1)^T u (not unit; surface_at normalises it). */
inline void hit_ellipsoid(HitV *hit, v3 o, v3 d, real4 r0, real4 r1, real4 r2, int i, int mat,
                          SkipV skip) {
    v3 fo, dd;
    map_ray(r0, r1, r2, o, d, &fo, &dd);
    realv a = v3_dot(dd, dd);
    rmask valid;
    realv t0, t1;
    if (!stable_roots(fo, dd, a, SPLAT(1) / a, R(1), &valid, &t0, &t1)) return;
    realv t = closed_root(t0, t1, valid, KIND_ELLIPSOID, i, skip);
    rmask ok = (t > SPLAT(T_MIN)) & (t < hit->t);
    if (!ANY(ok)) return;
    v3 u = v3_mad(dd, t, fo);
    intv iok = IMASK(ok);
    hit->t = SEL(hit->t, t, ok);
    hit->kind = SEL(hit->kind, (intv)(KIND_ELLIPSOID), iok);
    hit->index = SEL(hit->index, (intv)(i), iok);
    hit->mat = SEL(hit->mat, (intv)(mat), iok);
    hit->gx = SEL(hit->gx, u.x * r0.x + u.y * r1.x + u.z * r2.x, ok);
    hit->gy = SEL(hit->gy, u.x * r0.y + u.y * r1.y + u.z * r2.y, ok);
    hit->gz = SEL(hit->gz, u.x * r0.z + u.y * r1.z + u.z * r2.z, ok);
    hit->gw = SEL(hit->gw, SPLAT(0), ok);
#if HAS_INSTANCES
    hit->inst = SEL(hit->inst, (intv)(-1), iok);
#endif
}
#endif

/* Intersect the rays with one two-sided plane through p with unit normal n. */
inline void hit_plane(HitV *hit, v3 o, v3 d, real3 p, real3 n, int i, int mat, SkipV skip) {
    realv denom = v3_dots(d, n);
    realv t = (dot(p, n) - v3_dots(o, n)) / denom;
    rmask ok = (denom != SPLAT(0)) & (t > SPLAT(T_MIN)) & (t < hit->t);
#if BRASS_ROBUST
    ok &= NOT(RMASK((skip.kind == KIND_PLANE) & (skip.index == i)));
#endif
    keep(hit, ok, t, KIND_PLANE, i, mat, (real4)(n, dot(p, n)), -1);
}

/* Intersect the rays with one two-sided triangle v0, v0 + e1, v0 + e2
 * (Moller-Trumbore); the w components carry its unit normal.  inst: the
 * instance whose object space o, d are in, or -1 for a world triangle. */
inline void hit_triangle(HitV *hit, v3 o, v3 d, real4 v0w, real4 e1w, real4 e2w, int i, int mat,
                         SkipV skip, int inst) {
    real3 v0 = v0w.xyz, e1 = e1w.xyz, e2 = e2w.xyz;
    v3 p = v3_cross_s(d, e2);
    realv det = v3_dots(p, e1);
    realv inv = SPLAT(1) / det;
    v3 s = v3_subs(o, v0);
    realv u = v3_dot(s, p) * inv;
    v3 q = v3_make(s.y * e1.z - s.z * e1.y, s.z * e1.x - s.x * e1.z, s.x * e1.y - s.y * e1.x);
    realv v = v3_dot(d, q) * inv;
    realv t = v3_dots(q, e2) * inv;
    rmask ok = (det != SPLAT(0)) & (u >= SPLAT(0)) & (u <= SPLAT(1)) & (v >= SPLAT(0)) &
               (u + v <= SPLAT(1)) & (t > SPLAT(T_MIN)) & (t < hit->t);
#if BRASS_ROBUST
#if HAS_INSTANCES
    ok &= NOT(RMASK((skip.kind == KIND_TRIANGLE) & (skip.index == i) & (skip.inst == inst)));
#else
    ok &= NOT(RMASK((skip.kind == KIND_TRIANGLE) & (skip.index == i)));
#endif
#endif
    real3 n = (real3)(v0w.w, e1w.w, e2w.w);
    keep(hit, ok, t, KIND_TRIANGLE, i, mat, (real4)(n, dot(n, v0)), inst);
#if HAS_NORMALS
    hit->bu = SEL(hit->bu, u, ok);
    hit->bv = SEL(hit->bv, v, ok);
#endif
}

/* Move each lane's coordinate p off its surface along n (a component of the
 * unit normal, turned to the side the new ray leaves from) by OFFSET_ULPS
 * ulps of its own magnitude per unit of normal, or by a fixed step near 0
 * (Ray Tracing Gems, ch. 6, Waechter & Binder). */
inline realv offset_c(realv p, realv n) {
#if BRASS_FP64
    VN(long) of = VN(convert_long)((double)OFFSET_ULPS * n);
    VN(long) pi = VN(as_long)(p);
    realv moved = VN(as_double)(pi + SEL(of, -of, pi < 0));
    return SEL(moved, p + n * (1.0 / 1099511627776.0), fabs(p) < 1.0 / 32.0);
#else
    VN(int) of = VN(convert_int)((float)OFFSET_ULPS * n);
    VN(int) pi = VN(as_int)(p);
    realv moved = VN(as_float)(pi + SEL(of, -of, pi < 0));
    return SEL(moved, p + n * (1.0f / 65536.0f), fabs(p) < 1.0f / 32.0f);
#endif
}

/* The origin of a secondary ray from p on a surface with unit normal ng
 * turned to the side the ray leaves from. */
inline v3 offset_ray(v3 p, v3 ng) {
#if BRASS_ROBUST
    return v3_make(offset_c(p.x, ng.x), offset_c(p.y, ng.y), offset_c(p.z, ng.z));
#else
    return p;
#endif
}

/* For an any-hit query: retire the lanes that found a hit, flagging them in
 * *occluded; true when no lane is left. */
inline int retire(HitV *hit, rmask *occluded) {
    rmask found = RMASK(hit->kind != KIND_NONE);
    hit->t = SEL(hit->t, SPLAT(-1), found);
    *occluded |= found;
    return !ANY(hit->t > SPLAT(0));
}

/* The slab test's inverse direction; zero components are guarded so that
 * it never computes 0 * inf. */
inline v3 slab_inverse(v3 d) {
    realv tiny = SPLAT(1e-30);
    return v3_make(SPLAT(1) / SEL(d.x, copysign(tiny, d.x), fabs(d.x) < tiny),
                   SPLAT(1) / SEL(d.y, copysign(tiny, d.y), fabs(d.y) < tiny),
                   SPLAT(1) / SEL(d.z, copysign(tiny, d.z), fabs(d.z) < tiny));
}

/* Intersect with primitive k of `kind` (a sphere, an ellipsoid, a triangle, or
 * a shared shape's triangle seen through instance inst with material inst_mat). */
inline void hit_primitive(const Geometry *g, int kind, HitV *hit, v3 o, v3 d, realv a,
                          realv inv_a, int k, SkipV skip, int inst, int inst_mat) {
    if (kind == KIND_SPHERE)
        hit_sphere(hit, o, d, a, inv_a, g->spheres[k], k, g->sphere_mat[k], skip);
#if HAS_ELLIPSOIDS
    else if (kind == KIND_ELLIPSOID)
        hit_ellipsoid(hit, o, d, g->ellipsoids[3 * k], g->ellipsoids[3 * k + 1],
                      g->ellipsoids[3 * k + 2], k, g->ellipsoid_mat[k], skip);
#endif
#if HAS_INSTANCES
    else if (kind == KIND_SHAPE)
        hit_triangle(hit, o, d, g->shape_triangles[3 * k], g->shape_triangles[3 * k + 1],
                     g->shape_triangles[3 * k + 2], k, inst_mat, skip, inst);
#endif
    else
        hit_triangle(hit, o, d, g->triangles[3 * k], g->triangles[3 * k + 1],
                     g->triangles[3 * k + 2], k, g->triangle_mat[k], skip, -1);
}

/* Whether some live lane's slab interval of box `node` starts before its exit
 * and its current hit. */
inline int enters(global const real4 *box, int node, v3 o, v3 inv, realv t_hit) {
    real4 lo = box[2 * node], hi = box[2 * node + 1];
    realv tx0 = (lo.x - o.x) * inv.x, tx1 = (hi.x - o.x) * inv.x;
    realv ty0 = (lo.y - o.y) * inv.y, ty1 = (hi.y - o.y) * inv.y;
    realv tz0 = (lo.z - o.z) * inv.z, tz1 = (hi.z - o.z) * inv.z;
    realv t_in = fmax(fmax(fmin(tx0, tx1), fmin(ty0, ty1)), fmax(fmin(tz0, tz1), SPLAT(0)));
    realv t_out = fmin(fmin(fmax(tx0, tx1), fmax(ty0, ty1)), fmax(tz0, tz1));
    // Widen the exit a little: the slab arithmetic rounds (pbrt's 1+2g3)
    t_out = fmin(t_out * SPLAT(SLAB_WIDEN), t_hit);
    return ANY(t_in <= t_out);
}

/* Walk the BVH of `kind` from node `root` with all lanes, testing each
 * primitive of every leaf whose box some live lane enters before its
 * current hit.  With any_hit, lanes that found a hit retire at once (shadow
 * rays).  inst, inst_mat: the instance of a KIND_SHAPE walk (else unused). */
inline void traverse(const Geometry *g, int kind, int root, int inst, int inst_mat, HitV *hit,
                     v3 o, v3 d, v3 inv, realv a, realv inv_a, SkipV skip, int any_hit,
                     rmask *occluded) {
    global const real4 *box = kind == KIND_SPHERE ? g->sphere_box : g->triangle_box;
    global const int2 *link = kind == KIND_SPHERE ? g->sphere_link : g->triangle_link;
#if HAS_ELLIPSOIDS
    if (kind == KIND_ELLIPSOID) {
        box = g->ellipsoid_box;
        link = g->ellipsoid_link;
    }
#endif
#if HAS_INSTANCES
    if (kind == KIND_SHAPE) {
        box = g->shape_box;
        link = g->shape_link;
    }
#endif
    int stack[BVH_STACK];
    int sp = 0, node = root;
    for (;;) {
        if (enters(box, node, o, inv, hit->t)) {
            int2 l = link[node];
            if (l.y < 0) {
                stack[sp++] = -l.y;
                node = l.x;
                continue;
            }
            for (int k = l.x; k < l.x + l.y; ++k)
                hit_primitive(g, kind, hit, o, d, a, inv_a, k, skip, inst, inst_mat);
            if (any_hit && retire(hit, occluded)) break;
        }
        if (sp == 0) break;
        node = stack[--sp];
    }
}

#include "instances.h"

/* Find each lane's nearest surface with t in (T_MIN, hit->t); lanes with
 * hit->t < 0 are inactive.  With any_hit, stop each lane at its first hit
 * and flag it in *occluded. */
inline void intersect(const Geometry *g, HitV *hit, v3 o, v3 d, SkipV skip, int any_hit,
                      rmask *occluded) {
    // The slab test's inverse direction is made on first use
    v3 inv;
    int have_inv = 0;
#if HAS_PLANES
    for (int i = 0; i < g->n_planes; ++i) {
        hit_plane(hit, o, d, g->planes[2 * i].xyz, g->planes[2 * i + 1].xyz, i, g->plane_mat[i],
                  skip);
    }
    if (any_hit && retire(hit, occluded)) return;
#endif
#if HAS_SPHERES
    realv a = v3_dot(d, d);
    realv inv_a = SPLAT(1) / a;
    if (BRUTE_FORCE || g->n_spheres <= BVH_LEAF) {
        // A single leaf (or no tree): test every sphere
        for (int k = 0; k < g->n_spheres; ++k)
            hit_primitive(g, KIND_SPHERE, hit, o, d, a, inv_a, k, skip, -1, 0);
        if (any_hit) retire(hit, occluded);
    } else {
        inv = slab_inverse(d);
        have_inv = 1;
        traverse(g, KIND_SPHERE, 0, -1, 0, hit, o, d, inv, a, inv_a, skip, any_hit, occluded);
    }
    if (any_hit && !ANY(hit->t > SPLAT(0))) return;
#else
    realv a = SPLAT(0), inv_a = SPLAT(0);  // unused by triangles and ellipsoids
#endif
#if HAS_ELLIPSOIDS
    if (BRUTE_FORCE || g->n_ellipsoids <= BVH_LEAF) {
        for (int k = 0; k < g->n_ellipsoids; ++k)
            hit_primitive(g, KIND_ELLIPSOID, hit, o, d, a, inv_a, k, skip, -1, 0);
        if (any_hit) retire(hit, occluded);
    } else {
        if (!have_inv) inv = slab_inverse(d);
        have_inv = 1;
        traverse(g, KIND_ELLIPSOID, 0, -1, 0, hit, o, d, inv, a, inv_a, skip, any_hit, occluded);
    }
    if (any_hit && !ANY(hit->t > SPLAT(0))) return;
#endif
#if HAS_TRIANGLES
    if (BRUTE_FORCE) {
        for (int k = 0; k < g->n_triangles; ++k)
            hit_primitive(g, KIND_TRIANGLE, hit, o, d, a, inv_a, k, skip, -1, 0);
        if (any_hit) retire(hit, occluded);
    } else if (g->n_triangles > 0) {
        if (!have_inv) inv = slab_inverse(d);
        traverse(g, KIND_TRIANGLE, 0, -1, 0, hit, o, d, inv, a, inv_a, skip, any_hit, occluded);
    }
#endif
#if HAS_INSTANCES
    if (g->n_instances > 0) {
        if (any_hit && !ANY(hit->t > SPLAT(0))) return;
        if (!have_inv) inv = slab_inverse(d);
        traverse_instances(g, hit, o, d, inv, skip, any_hit, occluded);
    }
#endif
}

#endif /* BRASS_INTERSECT_H */
