/* trace.cl: the Brass Phong ray tracer, LANES pixels per work-item.
 *
 * The one integrator of every variant: a work-item renders a BLOCK_W x
 * BLOCK_H block of pixels, one lane each (4 x 4 in fp32 and 4 x 2 in fp64
 * packets, 1 x 1 for LANES = 1).  Beyond the geometry of intersect.h the
 * kernels take:
 *   materials  real4 (Ka, n), real4 (Kd, k_r), real4 (Ks, 0)
 *   lights     real4 (position or -unit direction, 1 point | 0 directional),
 *              real4 (colour x intensity, 0)
 *   camera     real4 origin, forward, right * h * aspect, true_up * h,
 *              background, ambient light
 * and write float RGB rows, row-major, for the blocks of the launch (tiles
 * are launched through the global offset).  The parameter lists are
 * generated (params.h, from kernels/abi.py).
 */

#include "intersect.h"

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
    while (ANY(pending)) {
        // Take the material of the first pending lane
        VSTORE(SEL((intv)(-1), mat, pending), ids);
        int m = -1;
        for (int k = 0; k < LANES && m < 0; ++k) m = ids[k];
        intv same = pending & (mat == m);
        rmask sel = RMASK(same);
        real4 a = materials[3 * m], b = materials[3 * m + 1], c = materials[3 * m + 2];
        s.ka_r = SEL(s.ka_r, SPLAT(a.x), sel);
        s.ka_g = SEL(s.ka_g, SPLAT(a.y), sel);
        s.ka_b = SEL(s.ka_b, SPLAT(a.z), sel);
        s.shin = SEL(s.shin, SPLAT(a.w), sel);
        s.kd_r = SEL(s.kd_r, SPLAT(b.x), sel);
        s.kd_g = SEL(s.kd_g, SPLAT(b.y), sel);
        s.kd_b = SEL(s.kd_b, SPLAT(b.z), sel);
        s.kr = SEL(s.kr, SPLAT(b.w), sel);
        s.ks_r = SEL(s.ks_r, SPLAT(c.x), sel);
        s.ks_g = SEL(s.ks_g, SPLAT(c.y), sel);
        s.ks_b = SEL(s.ks_b, SPLAT(c.z), sel);
        pending &= NOT(same);
        ++*distinct;
    }
    return s;
}

/* max(0, x)^n for each lane, with max(0, x)^0 = 1.
 * NOTE: computed as exp2(n log2 x), not pow: PoCL 3.1's vector pow is
 * slower, and its double8 pow returns inf or garbage for the lanes with
 * x < 0.5 whenever another lane is 0 (docs/design.md; benchmarks/breakdown.py
 * shows both).  x is floored at
 * the smallest normal so no infinity arises (safe under fast-math), and
 * max(0, x) = 0 is given its exact 0.
 * When the packet shares one exponent, lanes whose value would fall below
 * 2^-24 are skipped as a whole packet (x^n < 2^-24 iff x < 2^(-24/n)): the
 * error is below 6e-8, far under 1/255. */
inline realv phong_pow(realv x, realv n, rmask live, int uniform) {
    if (uniform) {
        real n0 = FIRST(n);
        if (n0 > R(0)) {
            real cut = exp2(R(-24) / n0);
            if (!ANY(live & (x > SPLAT(cut)))) return SPLAT(0);
        }
    }
    realv e = exp2(n * log2(fmax(x, SPLAT(REAL_MIN))));
    e = SEL(e, SPLAT(0), x <= SPLAT(0));
    return SEL(e, SPLAT(1), n == SPLAT(0));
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
    if (!ANY(near1)) return phong_pow(x, n, live, uniform);
    if (uniform && FIRST(n) > R(0) && !ANY(live & (x > SPLAT(exp2(R(-24) / FIRST(n))))))
        return SPLAT(0);
    v3 c = v3_make(r.y * v.z - r.z * v.y, r.z * v.x - r.x * v.z, r.x * v.y - r.y * v.x);
    realv s2 = fmin(v3_dot(c, c) / (rr * vv), SPLAT(R(0.75)));
    realv lg = log1p(-s2) * SPLAT(R(0.5 * 1.4426950408889634));  // log2(cos)
    if (ANY(live & (x > SPLAT(0)) & NOT(near1)))
        lg = SEL(log2(fmax(x, SPLAT(REAL_MIN))), lg, near1);
    realv e = exp2(n * lg);
    e = SEL(e, SPLAT(0), x <= SPLAT(0));
    return SEL(e, SPLAT(1), n == SPLAT(0));
#else
    return phong_pow(v3_dot(r, v), n, live, uniform);
#endif
}

/* A hit point and its frame. */
typedef struct {
    v3 p;              // the point (snapped onto a plane's or triangle's plane)
    v3 ng;             // the outward geometric normal, unit length
    v3 n;              // the shading normal, facing the incoming ray (n.d <= 0)
    rmask is_closed;   // a sphere or an ellipsoid: a ray may leave it inwards
} Surface;

#if HAS_INSTANCES
/* An object-space normal n brought to world space by instance k: (A^-1)^T n. */
inline real3 to_world(const Geometry *g, int k, real3 n) {
    global const real4 *r = g->instances + 3 * k;
    return n.x * r[0].xyz + n.y * r[1].xyz + n.z * r[2].xyz;
}

/* A corner normal of instance k's shape in world space, unit (as the host
 * makes a mesh's normals unit after the transform); w kept. */
inline real4 world_corner(const Geometry *g, int k, real4 n) {
    if (n.w == R(0)) return n;
    return (real4)(normalize(to_world(g, k, n.xyz)), n.w);
}

/* The world plane (unit normal, offset) of each instanced lane's hit, whose
 * record holds the object-space plane n.x = w: with m = (A^-1)^T n, the
 * world plane is m.(p - b) = w. */
inline void instance_plane(const Geometry *g, const HitV *hit, rmask on, v3 *c, realv *gw) {
    int inst[LANES];
    real cx[LANES], cy[LANES], cz[LANES], w[LANES];
    VSTORE(SEL((intv)(-1), hit->inst, IMASK(on)), inst);
    VSTORE(c->x, cx);
    VSTORE(c->y, cy);
    VSTORE(c->z, cz);
    VSTORE(*gw, w);
    for (int k = 0; k < LANES; ++k) {
        if (inst[k] < 0) continue;
        global const real4 *r = g->instances + 3 * inst[k];
        real3 m = to_world(g, inst[k], (real3)(cx[k], cy[k], cz[k]));
        real len = length(m);
        real3 b = (real3)(r[0].w, r[1].w, r[2].w);
        cx[k] = m.x / len;
        cy[k] = m.y / len;
        cz[k] = m.z / len;
        w[k] = (w[k] + dot(m, b)) / len;
    }
    *c = v3_make(VLOAD(cx), VLOAD(cy), VLOAD(cz));
    *gw = VLOAD(w);
}
#endif

#if HAS_NORMALS
/* The interpolated vertex normal b0 n_a + b1 n_b + b2 n_c (not unit) of each
 * lane's triangle hit, and in *smooth the lanes that have one (a triangle
 * with vertex normals); the corner normals are gathered lane by lane, an
 * instance's brought to world space first. */
inline v3 corner_mix(const Geometry *g, const HitV *hit, rmask live, rmask *smooth) {
    int kinds[LANES], idx[LANES], on[LANES], inst[LANES];
    real u[LANES], v[LANES], mx[LANES], my[LANES], mz[LANES];
    VSTORE(SEL((intv)(KIND_NONE), hit->kind, IMASK(live)), kinds);
    VSTORE(hit->index, idx);
    VSTORE(hit->bu, u);
    VSTORE(hit->bv, v);
#if HAS_INSTANCES
    VSTORE(hit->inst, inst);
#else
    for (int k = 0; k < LANES; ++k) inst[k] = -1;
#endif
    for (int k = 0; k < LANES; ++k) {
        real4 na = (real4)(R(0)), nb = na, nc = na;
        if (kinds[k] == KIND_TRIANGLE && inst[k] < 0 && g->n_normals > 0) {
            na = g->triangle_normals[3 * idx[k]];
            nb = g->triangle_normals[3 * idx[k] + 1];
            nc = g->triangle_normals[3 * idx[k] + 2];
        }
#if HAS_INSTANCES
        if (kinds[k] == KIND_TRIANGLE && inst[k] >= 0 && g->n_shape_normals > 0) {
            na = world_corner(g, inst[k], g->shape_normals[3 * idx[k]]);
            nb = world_corner(g, inst[k], g->shape_normals[3 * idx[k] + 1]);
            nc = world_corner(g, inst[k], g->shape_normals[3 * idx[k] + 2]);
        }
#endif
        real w = R(1) - u[k] - v[k];
        on[k] = na.w != R(0) ? -1 : 0;  // a vector mask's true, which RMASK widens
        mx[k] = w * na.x + u[k] * nb.x + v[k] * nc.x;
        my[k] = w * na.y + u[k] * nb.y + v[k] * nc.y;
        mz[k] = w * na.z + u[k] * nb.z + v[k] * nc.z;
    }
#if LANES == 1
    *smooth = on[0] != 0;
#else
    *smooth = RMASK(VLOAD(on));
#endif
    return v3_make(VLOAD(mx), VLOAD(my), VLOAD(mz));
}
#endif

/* The surface each lane's ray o + t d hit (hit->kind != KIND_NONE where live). */
inline Surface surface_at(const Geometry *g, const HitV *hit, v3 o, v3 d, rmask live) {
    Surface sf;
    v3 p = v3_mad(d, hit->t, o);
    rmask is_sphere = RMASK(hit->kind == KIND_SPHERE);
    rmask is_closed = is_sphere;
    v3 c = v3_make(hit->gx, hit->gy, hit->gz);
    realv gw = hit->gw;
#if HAS_INSTANCES
    // An instance's triangle was hit in object space: its plane to world space
    rmask in_inst = live & RMASK(hit->inst >= 0);
    if (ANY(in_inst)) instance_plane(g, hit, in_inst, &c, &gw);
#endif
    realv inv_r = SPLAT(1) / SEL(SPLAT(1), gw, is_sphere);
    v3 ng = v3_select(c, v3_scale(v3_sub(p, c), inv_r), is_sphere);
#if HAS_ELLIPSOIDS
    // An ellipsoid's hit carries its outward normal (A^-1)^T u, not unit
    rmask is_ellipsoid = RMASK(hit->kind == KIND_ELLIPSOID);
    is_closed |= is_ellipsoid;
    if (ANY(is_ellipsoid & live)) ng = v3_select(ng, v3_normalize(c), is_ellipsoid);
#endif
#if BRASS_ROBUST
    // Snap a plane's or triangle's hit onto its plane: o + t d carries t's rounding,
    // 1/sin(angle) ulps on a sliver triangle, more than the ulp offset covers
    // (a sliver's coplanar neighbour then shadows it)
    p = v3_sub(p, v3_scale(c, SEL(v3_dot(c, p) - gw, SPLAT(0), is_closed)));
#endif
    rmask back = v3_dot(ng, d) > SPLAT(0);
    sf.p = p;
    sf.ng = ng;
    sf.n = v3_select(ng, v3_neg(ng), back);
    sf.is_closed = is_closed;
#if HAS_NORMALS
    // Vertex normals (scene.md, Revision 2): Ns = normalize(b0 n_a + b1 n_b + b2 n_c),
    // turned to the facing Ng's side; a zero mix keeps Ng.  Only shading and the
    // mirror direction use it: offsets and self-exclusion stay geometric.
    rmask tri = live & RMASK(hit->kind == KIND_TRIANGLE);
#if HAS_INSTANCES
    int any_normals = g->n_normals > 0 || g->n_shape_normals > 0;
#else
    int any_normals = g->n_normals > 0;
#endif
    if (any_normals && ANY(tri)) {
        rmask smooth;
        v3 m = corner_mix(g, hit, tri, &smooth);
        realv len2 = v3_dot(m, m);
        smooth &= tri & (len2 > SPLAT(0));
        v3 ns = v3_scale(m, SPLAT(1) / sqrt(SEL(SPLAT(1), len2, smooth)));
        ns = v3_select(ns, v3_neg(ns), v3_dot(ns, sf.n) < SPLAT(0));
        sf.n = v3_select(sf.n, ns, smooth);
    }
#endif
    return sf;
}

/* The ambient term and each visible light's diffuse and specular terms at
 * the active lanes' surfaces, seen along d. */
inline v3 shade(const Geometry *g, global const real4 *lights, int n_lights, real3 ambient,
                const HitV *hit, const Surface *sf, v3 d, const MaterialV *s, rmask active,
                int uniform, int shadows) {
    v3 p = sf->p, ng = sf->ng, n = sf->n;
    v3 v = v3_neg(d);
    v3 sum = v3_make(ambient.x * s->ka_r, ambient.y * s->ka_g, ambient.z * s->ka_b);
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
        if (!ANY(lit)) continue;
        if (CAST_SHADOWS) {
            // Stop short of the light by pbrt's ShadowEpsilon, or go on forever
            realv t_max = is_point ? (R(1) - R(SHADOW_EPSILON)) * dist : SPLAT(T_FAR);
            rmask inward = v3_dot(l, ng) < SPLAT(0);
            SkipV self = skip_hit(hit, IMASK(sf->is_closed & inward));
            v3 origin = offset_ray(p, v3_select(ng, v3_neg(ng), inward));
            HitV sh = no_hit(SEL(SPLAT(-1), t_max, lit));
            rmask blocked = (rmask)(0);
            intersect(g, &sh, origin, l, self, 1, &blocked);
            lit &= NOT(blocked);
            if (!ANY(lit)) continue;
        }
        v3 r = v3_sub(v3_scale(n, R(2) * ndl), l);
        realv spec = phong_spec(r, v, s->shin, lit, uniform);
        sum.x += SEL(SPLAT(0), intensity.x * (s->kd_r * ndl + s->ks_r * spec), lit);
        sum.y += SEL(SPLAT(0), intensity.y * (s->kd_g * ndl + s->ks_g * spec), lit);
        sum.z += SEL(SPLAT(0), intensity.z * (s->kd_b * ndl + s->ks_b * spec), lit);
    }
    return sum;
}

/* Trace each lane's camera ray through up to DEPTH_LIMIT mirror bounces. */
inline v3 trace(const Geometry *g, global const real4 *materials, global const real4 *lights,
                int n_lights, real3 background, real3 ambient, v3 o, v3 d, int max_depth,
                int shadows) {
    v3 colour = v3_splat((real3)(R(0)));
    v3 weight = v3_splat((real3)(R(1)));
    SkipV skip = skip_nothing();
    rmask active = ALL_LANES;

    for (int depth = 0; depth <= DEPTH_LIMIT; ++depth) {
        HitV hit = no_hit(SEL(SPLAT(-1), SPLAT(T_FAR), active));
        rmask none = (rmask)(0);
        intersect(g, &hit, o, d, skip, 0, &none);

        // Rays that hit nothing take the background and retire
        rmask hitm = active & RMASK(hit.kind != KIND_NONE);
        rmask miss = active & NOT(hitm);
        colour.x += SEL(SPLAT(0), weight.x * background.x, miss);
        colour.y += SEL(SPLAT(0), weight.y * background.y, miss);
        colour.z += SEL(SPLAT(0), weight.z * background.z, miss);
        active = hitm;
        if (!ANY(active)) break;

        int distinct;
        MaterialV s = fetch_materials(materials, hit.mat, active, &distinct);
        Surface sf = surface_at(g, &hit, o, d, active);
        v3 lit = shade(g, lights, n_lights, ambient, &hit, &sf, d, &s, active, distinct == 1,
                       shadows);
        colour.x += SEL(SPLAT(0), weight.x * lit.x, active);
        colour.y += SEL(SPLAT(0), weight.y * lit.y, active);
        colour.z += SEL(SPLAT(0), weight.z * lit.z, active);

        // Follow the mirror ray while its weight and the depth budget allow
        active &= s.kr > SPLAT(0);
        if (depth == DEPTH_LIMIT || !ANY(active)) break;
        weight = v3_scale(weight, s.kr);
        d = v3_sub(d, v3_scale(sf.n, R(2) * v3_dot(d, sf.n)));
        rmask inward = v3_dot(d, sf.ng) < SPLAT(0);
        skip = skip_hit(&hit, IMASK(sf.is_closed & inward));
        o = offset_ray(sf.p, v3_select(sf.ng, v3_neg(sf.ng), inward));
    }
    return colour;
}

/* The lane's pixel: lanes fill a BLOCK_W x BLOCK_H block row by row. */
inline void lane_pixels(int bx, int by, realv *px, realv *py) {
    *px = LANE_X + (real)(bx * BLOCK_W);
    *py = LANE_Y + (real)(by * BLOCK_H);
}

/* The lanes' colours at pixels (px, py): the average of the k x k regular grid
 * of samples, offsets (i + 0.5) / k. */
inline v3 pixel_colours(const Geometry *g, global const real4 *materials,
                        global const real4 *lights, int n_lights, global const real4 *camera,
                        int width, int height, realv px, realv py, int max_depth, int spp_k,
                        int shadows) {
    real3 forward = camera[1].xyz;
    real3 right = camera[2].xyz;
    real3 up = camera[3].xyz;
    v3 origin = v3_splat(camera[0].xyz);
    v3 sum = v3_splat((real3)(R(0)));
    for (int sy = 0; sy < GRID; ++sy) {
        for (int sx = 0; sx < GRID; ++sx) {
            realv u = R(2) * (px + (sx + R(0.5)) / GRID) / width - R(1);
            realv w = R(1) - R(2) * (py + (sy + R(0.5)) / GRID) / height;
            v3 d = v3_normalize(v3_make(forward.x + u * right.x + w * up.x,
                                        forward.y + u * right.y + w * up.y,
                                        forward.z + u * right.z + w * up.z));
            v3 c = trace(g, materials, lights, n_lights, camera[4].xyz, camera[5].xyz,
                         origin, d, max_depth, shadows);
            sum = v3_add(sum, c);
        }
    }
    realv scale = SPLAT(R(1) / (GRID * GRID));
    return v3_make(sum.x * scale, sum.y * scale, sum.z * scale);
}

kernel void render(RENDER_PARAMS) {
    int bx = get_global_id(0);
    int by = get_global_id(1);
    Geometry g = GEOMETRY_INIT;
    realv px, py;
    lane_pixels(bx, by, &px, &py);
    v3 c = pixel_colours(&g, materials, lights, n_lights, camera, width, height, px, py,
                         max_depth, spp_k, shadows);
    real r[LANES], gr[LANES], b[LANES];
    VSTORE(c.x, r);
    VSTORE(c.y, gr);
    VSTORE(c.z, b);
    for (int k = 0; k < LANES; ++k) {
        int x = bx * BLOCK_W + k % BLOCK_W, y = by * BLOCK_H + k / BLOCK_W;
        if (x >= width || y >= height) continue;
        // image holds the rows from row0 on (a tile's band, or the whole image)
        size_t i = 3 * ((size_t)(y - row0) * width + x);
        image[i] = (float)r[k];
        image[i + 1] = (float)gr[k];
        image[i + 2] = (float)b[k];
    }
}

#if PIXEL_LIST
/* Render the n_pixels pixels listed in ``pixels`` (y * width + x each), LANES
 * entries per work-item, into ``image`` as compact RGB rows in list order (for
 * kernels/error_estimate.py).  Lanes past the list repeat its last entry and
 * write nothing; n_pixels >= 1. */
kernel void render_pixels(RENDER_PIXELS_PARAMS) {
    int base = get_global_id(0) * LANES;
    Geometry g = GEOMETRY_INIT;
    real fx[LANES], fy[LANES];
    for (int k = 0; k < LANES; ++k) {
        int p = pixels[min(base + k, n_pixels - 1)];
        fx[k] = (real)(p % width);
        fy[k] = (real)(p / width);
    }
    v3 c = pixel_colours(&g, materials, lights, n_lights, camera, width, height, VLOAD(fx),
                         VLOAD(fy), max_depth, spp_k, shadows);
    real r[LANES], gr[LANES], b[LANES];
    VSTORE(c.x, r);
    VSTORE(c.y, gr);
    VSTORE(c.z, b);
    for (int k = 0; k < LANES && base + k < n_pixels; ++k) {
        size_t i = 3 * (size_t)(base + k);
        image[i] = (float)r[k];
        image[i + 1] = (float)gr[k];
        image[i + 2] = (float)b[k];
    }
}
#endif

/* Write the primitive hit by the ray through each pixel's centre, as
 * kind << HIT_KIND_SHIFT | index, or -1 for a miss (for the accuracy suite). */
kernel void primary_hits(PRIMARY_HITS_PARAMS) {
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
    SkipV none = skip_nothing();
    HitV hit = no_hit(SPLAT(T_FAR));
    rmask unused = (rmask)(0);
    intersect(&g, &hit, v3_splat(camera[0].xyz), d, none, 0, &unused);
    int kinds[LANES], idx[LANES], inst[LANES];
    VSTORE(hit.kind, kinds);
    VSTORE(hit.index, idx);
#if HAS_INSTANCES
    VSTORE(hit.inst, inst);
#else
    for (int k = 0; k < LANES; ++k) inst[k] = -1;
#endif
    for (int k = 0; k < LANES; ++k) {
        int x = bx * BLOCK_W + k % BLOCK_W, y = by * BLOCK_H + k / BLOCK_W;
        if (x >= width || y >= height) continue;
        ids[(size_t)y * width + x] = kinds[k] == KIND_NONE ? -1 : (kinds[k] << HIT_KIND_SHIFT) + idx[k];
        inst_ids[(size_t)y * width + x] = kinds[k] == KIND_NONE ? -1 : inst[k];
    }
}
