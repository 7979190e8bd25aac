/* trace.cl: the Brass Phong ray tracer, one packet of LANES pixels per work-item.
 *
 * A work-item renders a BLOCK_W x BLOCK_H block of pixels (4 x 4 in fp32,
 * 4 x 2 in fp64), one lane each.  Scene data arrive as flat arrays built by
 * kernels/render.py, in camera-relative coordinates for the robust variant:
 *   spheres    real4 (centre.xyz, radius), in BVH leaf order
 *   planes     real4 (point.xyz, 0), real4 (unit normal, 0)
 *   triangles  real4 (v0, n.x), real4 (e1 = v1 - v0, n.y), real4 (e2 = v2 - v0, n.z),
 *              in BVH leaf order, n the unit geometric normal cross(e1, e2)
 *   *_box      real4 lo, real4 hi per BVH node (rounded outwards)
 *   *_link     int2 per node, root first: leaf (first primitive, count > 0);
 *              interior (left child, -right child)
 *   materials  real4 (Ka, n), real4 (Kd, k_r), real4 (Ks, 0)
 *   lights     real4 (position or -unit direction, 1 point | 0 directional),
 *              real4 (colour x intensity, 0)
 *   camera     real4 origin, forward, right * h * aspect, true_up * h,
 *              background, ambient light
 */

#include "packet.h"

#define BVH_STACK 64
#define BVH_LEAF 4  // kernels/bvh.py LEAF_SIZE: at most this many primitives make one leaf

typedef struct {
    global const real4 *spheres;
    global const int *sphere_mat;
    int n_spheres;
    global const real4 *sphere_box;
    global const int2 *sphere_link;
    global const real4 *planes;
    global const int *plane_mat;
    int n_planes;
    global const real4 *triangles;
    global const int *triangle_mat;
    int n_triangles;
    global const real4 *triangle_box;
    global const int2 *triangle_link;
} Geometry;

/* Walk one BVH with the whole packet, calling HIT(k) on each primitive k of
 * every leaf whose box some live lane enters before its current hit.
 * With ANY_HIT, lanes that found a hit retire at once (shadow rays). */
#define TRAVERSE(box, link, HIT, ANY_HIT)                                             \
    do {                                                                              \
        if (!have_inv) {                                                              \
            /* Guard zero components so the slab test never computes 0 * inf */    \
            inv = v3_make(SPLAT(1) / select(d.x, copysign(tiny, d.x), fabs(d.x) < tiny), \
                          SPLAT(1) / select(d.y, copysign(tiny, d.y), fabs(d.y) < tiny), \
                          SPLAT(1) / select(d.z, copysign(tiny, d.z), fabs(d.z) < tiny)); \
            have_inv = 1;                                                             \
        }                                                                             \
        int stack[BVH_STACK];                                                         \
        int sp = 0, node = 0;                                                         \
        for (;;) {                                                                    \
            real4 lo = box[2 * node], hi = box[2 * node + 1];                         \
            realv tx0 = (lo.x - o.x) * inv.x, tx1 = (hi.x - o.x) * inv.x;             \
            realv ty0 = (lo.y - o.y) * inv.y, ty1 = (hi.y - o.y) * inv.y;             \
            realv tz0 = (lo.z - o.z) * inv.z, tz1 = (hi.z - o.z) * inv.z;             \
            realv t_in = fmax(fmax(fmin(tx0, tx1), fmin(ty0, ty1)),                   \
                              fmax(fmin(tz0, tz1), SPLAT(0)));                        \
            realv t_out = fmin(fmin(fmax(tx0, tx1), fmax(ty0, ty1)), fmax(tz0, tz1)); \
            /* Widen the exit a little: the slab arithmetic rounds (pbrt's 1+2g3) */  \
            t_out = fmin(t_out * SPLAT(SLAB_WIDEN), hit->t);                          \
            if (any(t_in <= t_out)) {                                                 \
                int2 l = link[node];                                                  \
                if (l.y < 0) {                                                        \
                    stack[sp++] = -l.y;                                               \
                    node = l.x;                                                       \
                    continue;                                                         \
                }                                                                     \
                for (int k = l.x; k < l.x + l.y; ++k) HIT(k);                         \
                if (ANY_HIT) {                                                        \
                    rmask found = RMASK(hit->kind != KIND_NONE);                      \
                    hit->t = select(hit->t, SPLAT(-1), found);                        \
                    *occluded |= found;                                               \
                    if (!any(hit->t > SPLAT(0))) break;                               \
                }                                                                     \
            }                                                                         \
            if (sp == 0) break;                                                       \
            node = stack[--sp];                                                       \
        }                                                                             \
    } while (0)

#if BRASS_FP64
#define SLAB_WIDEN (1.0 + 1e-14)
#else
#define SLAB_WIDEN (1.0f + 1e-6f)
#endif

/* Find each lane's nearest surface with t in (T_MIN, hit->t); lanes with
 * hit->t < 0 are inactive.  With any_hit, stop each lane at its first hit
 * and flag it in *occluded. */
inline void intersect(const Geometry *g, HitV *hit, v3 o, v3 d, SkipV skip, int any_hit,
                      rmask *occluded) {
    // The slab test's inverse direction is made on first use (TRAVERSE)
    realv tiny = SPLAT(1e-30);
    v3 inv;
    int have_inv = 0;
#if HAS_PLANES
    for (int i = 0; i < g->n_planes; ++i) {
        hit_plane(hit, o, d, g->planes[2 * i].xyz, g->planes[2 * i + 1].xyz, i, g->plane_mat[i],
                  skip);
    }
    if (any_hit) {
        rmask found = RMASK(hit->kind != KIND_NONE);
        hit->t = select(hit->t, SPLAT(-1), found);
        *occluded |= found;
        if (!any(hit->t > SPLAT(0))) return;
    }
#endif
#if HAS_SPHERES
    realv a = v3_dot(d, d);
    realv inv_a = SPLAT(1) / a;
#define HIT_SPHERE(k) hit_sphere(hit, o, d, a, inv_a, g->spheres[k], k, g->sphere_mat[k], skip)
    if (g->n_spheres <= BVH_LEAF) {
        // A single leaf: skip the tree
        for (int k = 0; k < g->n_spheres; ++k) HIT_SPHERE(k);
        if (any_hit) {
            rmask found = RMASK(hit->kind != KIND_NONE);
            hit->t = select(hit->t, SPLAT(-1), found);
            *occluded |= found;
        }
    } else {
        TRAVERSE(g->sphere_box, g->sphere_link, HIT_SPHERE, any_hit);
    }
#undef HIT_SPHERE
    if (any_hit && !any(hit->t > SPLAT(0))) return;
#endif
#if HAS_TRIANGLES
    if (g->n_triangles > 0) {
#define HIT_TRIANGLE(k)                                                                 \
    hit_triangle(hit, o, d, g->triangles[3 * (k)], g->triangles[3 * (k) + 1],           \
                 g->triangles[3 * (k) + 2], k, g->triangle_mat[k], skip)
        TRAVERSE(g->triangle_box, g->triangle_link, HIT_TRIANGLE, any_hit);
#undef HIT_TRIANGLE
    }
#endif
}

/* The material of each lane's hit, fetched once per distinct material in
 * the packet (most packets see one or two). */
typedef struct {
    realv ka_r, ka_g, ka_b, shin, kd_r, kd_g, kd_b, kr, ks_r, ks_g, ks_b;
} MaterialV;

inline MaterialV fetch_materials(global const real4 *materials, intv mat, rmask live,
                                 int *distinct) {
    MaterialV s = {SPLAT(0), SPLAT(0), SPLAT(0), SPLAT(0), SPLAT(0), SPLAT(0),
                   SPLAT(0), SPLAT(0), SPLAT(0), SPLAT(0), SPLAT(0)};
    intv pending = IMASK(live);
    int ids[LANES];
    *distinct = 0;
    while (any(pending)) {
        // Take the material of the first pending lane
        VSTOREI(select((intv)(-1), mat, pending), ids);
        int m = -1;
        for (int k = 0; k < LANES && m < 0; ++k) m = ids[k];
        intv same = pending & (mat == m);
        rmask sel = RMASK(same);
        real4 a = materials[3 * m], b = materials[3 * m + 1], c = materials[3 * m + 2];
        s.ka_r = select(s.ka_r, SPLAT(a.x), sel);
        s.ka_g = select(s.ka_g, SPLAT(a.y), sel);
        s.ka_b = select(s.ka_b, SPLAT(a.z), sel);
        s.shin = select(s.shin, SPLAT(a.w), sel);
        s.kd_r = select(s.kd_r, SPLAT(b.x), sel);
        s.kd_g = select(s.kd_g, SPLAT(b.y), sel);
        s.kd_b = select(s.kd_b, SPLAT(b.z), sel);
        s.kr = select(s.kr, SPLAT(b.w), sel);
        s.ks_r = select(s.ks_r, SPLAT(c.x), sel);
        s.ks_g = select(s.ks_g, SPLAT(c.y), sel);
        s.ks_b = select(s.ks_b, SPLAT(c.z), sel);
        pending &= ~same;
        ++*distinct;
    }
    return s;
}

/* max(0, x)^n for each lane, with max(0, x)^0 = 1.
 * NOTE: computed as exp2(n log2 x), not pow: PoCL 3.1's vector pow is 4x
 * slower here, and its double8 pow returns inf or garbage for the lanes
 * with x < 0.5 whenever another lane is 0 (measured by benchmarks/breakdown.py;
 * scalar and float16 pow are right).  x is floored at
 * the smallest normal so no infinity arises (safe under fast-math), and
 * max(0, x) = 0 is given its exact 0.
 * When the packet shares one exponent, lanes whose value would fall below
 * 2^-24 are skipped as a whole packet (x^n < 2^-24 iff x < 2^(-24/n)): the
 * error is below 6e-8, far under 1/255. */
inline realv phong_pow(realv x, realv n, rmask live, int uniform) {
    if (uniform) {
        real n0 = n.s0;
        if (n0 > R(0)) {
            real cut = exp2(R(-24) / n0);
            if (!any(live & (x > SPLAT(cut)))) return SPLAT(0);
        }
    }
    realv e = exp2(n * log2(fmax(x, SPLAT(REAL_MIN))));
    e = select(e, SPLAT(0), x <= SPLAT(0));
    return select(e, SPLAT(1), n == SPLAT(0));
}

/* max(0, cos(r, v))^n for each lane, accurate where the cosine is near 1.
 * NOTE: near 1, r.v rounds to a multiple of 2^-24 and the power multiplies
 * that error by n (154/255 at n = 10^6 on the hard cases), so there the
 * cosine is taken through sin^2 = |r x v|^2 / (|r|^2 |v|^2), whose rounding
 * error is relative: cos^n = exp2(n/2 log2(1 - sin^2)), the log by log1p.
 * r and v need not have unit length.  The naive variant keeps r.v. */
inline realv phong_spec(v3 r, v3 v, realv n, rmask live, int uniform) {
#if BRASS_ROBUST
    realv rr = v3_dot(r, r), vv = v3_dot(v, v);
    realv x = v3_dot(r, v) * rsqrt(rr * vv);
    // Below n = 256 the rounding of r.v costs under n 2^-24 < 2e-5: keep the plain form
    rmask near1 = live & (x > SPLAT(R(0.5))) & (n > SPLAT(R(256)));
    if (!any(near1)) return phong_pow(x, n, live, uniform);
    if (uniform && n.s0 > R(0) && !any(live & (x > SPLAT(exp2(R(-24) / n.s0)))))
        return SPLAT(0);
    v3 c = v3_make(r.y * v.z - r.z * v.y, r.z * v.x - r.x * v.z, r.x * v.y - r.y * v.x);
    realv s2 = fmin(v3_dot(c, c) / (rr * vv), SPLAT(R(0.75)));
    realv lg = log1p(-s2) * SPLAT(R(0.5 * 1.4426950408889634));  // log2(cos)
    if (any(live & (x > SPLAT(0)) & ~near1))
        lg = select(log2(fmax(x, SPLAT(REAL_MIN))), lg, near1);
    realv e = exp2(n * lg);
    e = select(e, SPLAT(0), x <= SPLAT(0));
    return select(e, SPLAT(1), n == SPLAT(0));
#else
    return phong_pow(v3_dot(r, v), n, live, uniform);
#endif
}

/* Trace one packet of camera rays through up to DEPTH_LIMIT mirror bounces. */
inline v3 trace(const Geometry *g, global const real4 *materials, global const real4 *lights,
                int n_lights, real3 background, real3 ambient, v3 o, v3 d, int max_depth,
                int shadows) {
    v3 colour = v3_splat((real3)(R(0)));
    v3 weight = v3_splat((real3)(R(1)));
    SkipV skip = {(intv)(KIND_NONE), (intv)(-1), (intv)(0)};
    rmask active = (rmask)(-1);

    for (int depth = 0; depth <= DEPTH_LIMIT; ++depth) {
        HitV hit = {select(SPLAT(-1), SPLAT(T_FAR), active), (intv)(KIND_NONE), (intv)(-1)};
        hit.mat = (intv)(0);
        hit.gx = hit.gy = hit.gz = hit.gw = SPLAT(0);
        rmask none = (rmask)(0);
        intersect(g, &hit, o, d, skip, 0, &none);

        // Rays that hit nothing take the background and retire
        rmask hitm = active & RMASK(hit.kind != KIND_NONE);
        rmask miss = active & ~hitm;
        colour.x += select(SPLAT(0), weight.x * background.x, miss);
        colour.y += select(SPLAT(0), weight.y * background.y, miss);
        colour.z += select(SPLAT(0), weight.z * background.z, miss);
        active = hitm;
        if (!any(active)) break;

        // Build the shading frame; N faces the incoming ray (N.d <= 0)
        int distinct;
        MaterialV s = fetch_materials(materials, hit.mat, active, &distinct);
        int uniform = distinct == 1;
        v3 p = v3_mad(d, hit.t, o);
        rmask is_sphere = RMASK(hit.kind == KIND_SPHERE);
        v3 c = v3_make(hit.gx, hit.gy, hit.gz);
        realv inv_r = SPLAT(1) / select(SPLAT(1), hit.gw, is_sphere);
        v3 ng = v3_select(c, v3_scale(v3_sub(p, c), inv_r), is_sphere);
#if BRASS_ROBUST
        // Snap a plane's or triangle's hit onto its plane: o + t d carries t's rounding,
        // 1/sin(angle) ulps on a sliver triangle, more than the ulp offset below covers
        // (a sliver's coplanar neighbour then shadows it)
        p = v3_sub(p, v3_scale(c, select(v3_dot(c, p) - hit.gw, SPLAT(0), is_sphere)));
#endif
        rmask back = v3_dot(ng, d) > SPLAT(0);
        v3 n = v3_select(ng, v3_neg(ng), back);
        v3 v = v3_neg(d);

        // Sum the ambient term and each visible light's diffuse and specular terms
        v3 shade = v3_make(ambient.x * s.ka_r, ambient.y * s.ka_g, ambient.z * s.ka_b);
        for (int li = 0; li < LIGHT_COUNT(n_lights); ++li) {
            real4 lp = lights[2 * li];
            real3 intensity = lights[2 * li + 1].xyz;
            int is_point = lp.w != R(0);
            v3 to_light = is_point ? v3_neg(v3_subs(p, lp.xyz)) : v3_splat(lp.xyz);
            realv dist = sqrt(v3_dot(to_light, to_light));
            // A point light exactly at p has no direction: it adds nothing
            rmask lit = active & (dist > SPLAT(0));
            v3 l = v3_scale(to_light, SPLAT(1) / dist);
            realv ndl = v3_dot(n, l);
            lit &= ndl > SPLAT(0);
            if (!any(lit)) continue;
            if (CAST_SHADOWS) {
                // Stop short of the light by pbrt's ShadowEpsilon, or go on forever
                realv t_max = is_point ? (R(1) - R(1e-4)) * dist : SPLAT(T_FAR);
                rmask inward = v3_dot(l, ng) < SPLAT(0);
                SkipV self = {hit.kind, hit.index, IMASK(is_sphere & inward)};
                v3 origin = offset_packet(p, v3_select(ng, v3_neg(ng), inward));
                HitV sh = {select(SPLAT(-1), t_max, lit), (intv)(KIND_NONE), (intv)(-1)};
                sh.mat = (intv)(0);
                sh.gx = sh.gy = sh.gz = sh.gw = SPLAT(0);
                rmask blocked = (rmask)(0);
                intersect(g, &sh, origin, l, self, 1, &blocked);
                lit &= ~blocked;
                if (!any(lit)) continue;
            }
            v3 r = v3_sub(v3_scale(n, R(2) * ndl), l);
            realv spec = phong_spec(r, v, s.shin, lit, uniform);
            shade.x += select(SPLAT(0), intensity.x * (s.kd_r * ndl + s.ks_r * spec), lit);
            shade.y += select(SPLAT(0), intensity.y * (s.kd_g * ndl + s.ks_g * spec), lit);
            shade.z += select(SPLAT(0), intensity.z * (s.kd_b * ndl + s.ks_b * spec), lit);
        }
        colour.x += select(SPLAT(0), weight.x * shade.x, active);
        colour.y += select(SPLAT(0), weight.y * shade.y, active);
        colour.z += select(SPLAT(0), weight.z * shade.z, active);

        // Follow the mirror ray while its weight and the depth budget allow
        active &= s.kr > SPLAT(0);
        if (depth == DEPTH_LIMIT || !any(active)) break;
        weight = v3_scale(weight, s.kr);
        d = v3_sub(d, v3_scale(n, R(2) * v3_dot(d, n)));
        rmask inward = v3_dot(d, ng) < SPLAT(0);
        skip.kind = hit.kind;
        skip.index = hit.index;
        skip.far_only = IMASK(is_sphere & inward);
        o = offset_packet(p, v3_select(ng, v3_neg(ng), inward));
    }
    return colour;
}

/* The lane's pixel: lanes fill a BLOCK_W x BLOCK_H block row by row. */
inline void lane_pixels(int bx, int by, realv *px, realv *py) {
#if LANES == 16
    const realv lx = (realv)(0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3);
    const realv ly = (realv)(0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3);
#else
    const realv lx = (realv)(0, 1, 2, 3, 0, 1, 2, 3);
    const realv ly = (realv)(0, 0, 0, 0, 1, 1, 1, 1);
#endif
    *px = lx + (real)(bx * BLOCK_W);
    *py = ly + (real)(by * BLOCK_H);
}

#define GEOMETRY_PARAMS                                                                    \
    global const real4 *spheres, global const int *sphere_mat, int n_spheres,             \
        global const real4 *sphere_box, global const int2 *sphere_link,                   \
        global const real4 *planes, global const int *plane_mat, int n_planes,            \
        global const real4 *triangles, global const int *triangle_mat, int n_triangles,   \
        global const real4 *triangle_box, global const int2 *triangle_link
#define GEOMETRY_INIT                                                                      \
    {spheres,   sphere_mat,   n_spheres,   sphere_box,   sphere_link,                    \
     planes,    plane_mat,    n_planes,    triangles,    triangle_mat,                   \
     n_triangles, triangle_box, triangle_link}

kernel void render(GEOMETRY_PARAMS, global const real4 *materials, global const real4 *lights,
                   int n_lights, global const real4 *camera, int width, int height,
                   int max_depth, int spp_k, int shadows, global float *image) {
    int bx = get_global_id(0);
    int by = get_global_id(1);
    Geometry g = GEOMETRY_INIT;
    real3 forward = camera[1].xyz;
    real3 right = camera[2].xyz;
    real3 up = camera[3].xyz;
    v3 origin = v3_splat(camera[0].xyz);
    realv px, py;
    lane_pixels(bx, by, &px, &py);

    // Average the k x k regular grid of samples, offsets (i + 0.5) / k
    v3 sum = v3_splat((real3)(R(0)));
    for (int sy = 0; sy < GRID; ++sy) {
        for (int sx = 0; sx < GRID; ++sx) {
            realv u = R(2) * (px + (sx + R(0.5)) / GRID) / width - R(1);
            realv w = R(1) - R(2) * (py + (sy + R(0.5)) / GRID) / height;
            v3 d = v3_normalize(v3_make(forward.x + u * right.x + w * up.x,
                                        forward.y + u * right.y + w * up.y,
                                        forward.z + u * right.z + w * up.z));
            v3 c = trace(&g, materials, lights, n_lights, camera[4].xyz, camera[5].xyz,
                         origin, d, max_depth, shadows);
            sum = v3_add(sum, c);
        }
    }
    realv scale = SPLAT(R(1) / (GRID * GRID));
    real r[LANES], gr[LANES], b[LANES];
    VSTORE(sum.x * scale, r);
    VSTORE(sum.y * scale, gr);
    VSTORE(sum.z * scale, b);
    for (int k = 0; k < LANES; ++k) {
        int x = bx * BLOCK_W + k % BLOCK_W, y = by * BLOCK_H + k / BLOCK_W;
        if (x >= width || y >= height) continue;
        size_t i = 3 * ((size_t)y * width + x);
        image[i] = (float)r[k];
        image[i + 1] = (float)gr[k];
        image[i + 2] = (float)b[k];
    }
}

/* Write the primitive hit by the ray through each pixel's centre, as
 * kind * 2^28 + index, or -1 for a miss (for the accuracy suite). */
kernel void primary_hits(GEOMETRY_PARAMS, global const real4 *camera, int width, int height,
                         global int *ids) {
    int bx = get_global_id(0);
    int by = get_global_id(1);
    Geometry g = GEOMETRY_INIT;
    realv px, py;
    lane_pixels(bx, by, &px, &py);
    realv u = R(2) * (px + R(0.5)) / width - R(1);
    realv w = R(1) - R(2) * (py + R(0.5)) / height;
    real3 f = camera[1].xyz, r = camera[2].xyz, up = camera[3].xyz;
    v3 d = v3_normalize(v3_make(f.x + u * r.x + w * up.x, f.y + u * r.y + w * up.y,
                                f.z + u * r.z + w * up.z));
    SkipV none = {(intv)(KIND_NONE), (intv)(-1), (intv)(0)};
    HitV hit = {SPLAT(T_FAR), (intv)(KIND_NONE), (intv)(-1)};
    hit.mat = (intv)(0);
    hit.gx = hit.gy = hit.gz = hit.gw = SPLAT(0);
    rmask unused = (rmask)(0);
    intersect(&g, &hit, v3_splat(camera[0].xyz), d, none, 0, &unused);
    int kinds[LANES], idx[LANES];
    VSTOREI(hit.kind, kinds);
    VSTOREI(hit.index, idx);
    for (int k = 0; k < LANES; ++k) {
        int x = bx * BLOCK_W + k % BLOCK_W, y = by * BLOCK_H + k / BLOCK_W;
        if (x >= width || y >= height) continue;
        ids[(size_t)y * width + x] = kinds[k] == KIND_NONE ? -1 : (kinds[k] << 28) + idx[k];
    }
}
