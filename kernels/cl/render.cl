/* render.cl: the Brass Phong ray tracer, one work-item per pixel.
 *
 * Scene data arrive as flat arrays built by kernels/render.py (in camera-
 * relative coordinates for the robust variant):
 *   spheres    real4 (centre.xyz, radius)                    per sphere
 *   planes     real4 (point.xyz, 0), real4 (unit normal, 0)   per plane
 *   triangles  real4 v0, real4 e1 = v1 - v0, real4 e2 = v2 - v0
 *   materials  real4 (Ka, n), real4 (Kd, k_r), real4 (Ks, 0)   per material
 *   lights     real4 (position or -unit direction, 1 point | 0 directional),
 *              real4 (colour x intensity, 0)                  per light
 *   camera     real4 origin, forward, right * h * aspect, true_up * h,
 *              background, ambient light
 * and each object's material index in `*_mat`.  The image is float RGB,
 * row-major, written for rows [row0, row0 + rows) through the global offset.
 */

#include "brass.h"

typedef struct {
    global const real4 *spheres;
    global const int *sphere_mat;
    int n_spheres;
    global const real4 *planes;
    global const int *plane_mat;
    int n_planes;
    global const real4 *triangles;
    global const int *triangle_mat;
    int n_triangles;
} Geometry;

/* Find the nearest surface along a ray with t in (0, t_max), honouring the
 * primitive the ray leaves. */
inline Hit nearest_hit(const Geometry *g, real3 o, real3 d, real t_max, Skip skip) {
    Hit hit = {t_max, KIND_NONE, -1};
#if HAS_SPHERES
    for (int i = 0; i < g->n_spheres; ++i) {
        int self = skipped(skip, KIND_SPHERE, i);
        // A ray leaving a sphere's outside can never meet that sphere again
        if (self && !skip.far_only) continue;
        real t = intersect_sphere(o, d, g->spheres[i], self);
        if (t < hit.t) { hit.t = t; hit.kind = KIND_SPHERE; hit.index = i; }
    }
#endif
#if HAS_PLANES
    for (int i = 0; i < g->n_planes; ++i) {
        if (skipped(skip, KIND_PLANE, i)) continue;
        real t = intersect_plane(o, d, g->planes[2 * i].xyz, g->planes[2 * i + 1].xyz);
        if (t < hit.t) { hit.t = t; hit.kind = KIND_PLANE; hit.index = i; }
    }
#endif
#if HAS_TRIANGLES
    for (int i = 0; i < g->n_triangles; ++i) {
        if (skipped(skip, KIND_TRIANGLE, i)) continue;
        global const real4 *tri = g->triangles + 3 * i;
        real t = intersect_triangle(o, d, tri[0].xyz, tri[1].xyz, tri[2].xyz);
        if (t < hit.t) { hit.t = t; hit.kind = KIND_TRIANGLE; hit.index = i; }
    }
#endif
    return hit;
}

/* Tell whether any surface lies on the ray within (0, t_max). */
inline int occluded(const Geometry *g, real3 o, real3 d, real t_max, Skip skip) {
    // NOTE: the nearest-hit search doubles as the any-hit query here; the
    // acceleration structure brings a first-hit exit later.
    return nearest_hit(g, o, d, t_max, skip).kind != KIND_NONE;
}

/* The outward geometric normal (unit length) of the primitive at p. */
inline real3 geometric_normal(const Geometry *g, Hit hit, real3 p) {
#if HAS_SPHERES
    if (hit.kind == KIND_SPHERE) {
        real4 s = g->spheres[hit.index];
        return (p - s.xyz) / s.w;
    }
#endif
#if HAS_PLANES
    if (hit.kind == KIND_PLANE) return g->planes[2 * hit.index + 1].xyz;
#endif
#if HAS_TRIANGLES
    if (hit.kind == KIND_TRIANGLE) {
        // The host's float64 unit normal: a sliver's float32 edges may be parallel
        global const real4 *tri = g->triangles + 3 * hit.index;
        return (real3)(tri[0].w, tri[1].w, tri[2].w);
    }
#endif
    return (real3)(R(0), R(0), R(1));
}

/* A point of the plane or triangle hit (unused for a sphere). */
inline real3 surface_point(const Geometry *g, Hit hit) {
#if HAS_PLANES
    if (hit.kind == KIND_PLANE) return g->planes[2 * hit.index].xyz;
#endif
#if HAS_TRIANGLES
    if (hit.kind == KIND_TRIANGLE) return g->triangles[3 * hit.index].xyz;
#endif
    return (real3)(R(0));
}

inline int material_of(const Geometry *g, Hit hit) {
#if HAS_SPHERES
    if (hit.kind == KIND_SPHERE) return g->sphere_mat[hit.index];
#endif
#if HAS_PLANES
    if (hit.kind == KIND_PLANE) return g->plane_mat[hit.index];
#endif
#if HAS_TRIANGLES
    if (hit.kind == KIND_TRIANGLE) return g->triangle_mat[hit.index];
#endif
    return 0;
}

/* The record of the primitive a new ray leaves along direction d from a hit
 * with outward normal ng. */
inline Skip leaving(Hit hit, real3 ng, real3 d) {
    Skip s = {hit.kind, hit.index, hit.kind == KIND_SPHERE && dot(d, ng) < R(0)};
    return s;
}

/* Trace one camera ray through up to MAX_DEPTH mirror bounces. */
inline real3 trace(const Geometry *g, global const real4 *materials, global const real4 *lights,
                   int n_lights, real3 background, real3 ambient, real3 o, real3 d,
                   int max_depth, int shadows) {
    real3 colour = (real3)(R(0));
    real3 weight = (real3)(R(1));
    Skip skip = {KIND_NONE, -1, 0};

    for (int depth = 0; depth <= DEPTH_LIMIT; ++depth) {
        Hit hit = nearest_hit(g, o, d, T_FAR, skip);
        if (hit.kind == KIND_NONE) {
            colour += weight * background;
            break;
        }

        // Build the shading frame; N faces the incoming ray (N.d <= 0)
        real3 p = o + hit.t * d;
        real3 ng = geometric_normal(g, hit, p);
#if BRASS_ROBUST
        // Snap a plane's or triangle's hit onto its plane: o + t d carries t's rounding,
        // 1/sin(angle) ulps on a sliver triangle, more than offset_ray covers
        if (hit.kind != KIND_SPHERE) p -= (dot(ng, p) - dot(ng, surface_point(g, hit))) * ng;
#endif
        real3 n = dot(ng, d) > R(0) ? -ng : ng;
        real3 v = -d;
        int m = material_of(g, hit);
        real4 ka_n = materials[3 * m];
        real4 kd_kr = materials[3 * m + 1];
        real3 ks = materials[3 * m + 2].xyz;

        // Sum the ambient term and each visible light's diffuse and specular terms
        real3 shade = ambient * ka_n.xyz;
        for (int li = 0; li < LIGHT_COUNT(n_lights); ++li) {
            real4 lp = lights[2 * li];
            real3 intensity = lights[2 * li + 1].xyz;
            real3 to_light = lp.w != R(0) ? lp.xyz - p : lp.xyz;
            real dist = length(to_light);
            // A point light exactly at p has no direction: it adds nothing
            if (!(dist > R(0))) continue;
            real3 l = to_light / dist;
            real ndl = dot(n, l);
            if (ndl <= R(0)) continue;
            if (CAST_SHADOWS) {
                // Stop short of the light by pbrt's ShadowEpsilon, or go on forever
                real t_max = lp.w != R(0) ? (R(1) - R(1e-4)) * dist : T_FAR;
                Skip self = leaving(hit, ng, l);
                real3 origin = offset_ray(p, dot(l, ng) < R(0) ? -ng : ng);
                if (occluded(g, origin, l, t_max, self)) continue;
            }
            real3 r = R(2) * ndl * n - l;
            // NOTE: pow(0, 0) is 1, as the spec's max(0, x)^0 = 1 requires
            real spec = phong_specular(r, v, ka_n.w);
            shade += intensity * (kd_kr.xyz * ndl + ks * spec);
        }
        colour += weight * shade;

        // Follow the mirror ray while its weight and the depth budget allow
        if (depth == DEPTH_LIMIT || kd_kr.w == R(0)) break;
        weight *= kd_kr.w;
        d = d - R(2) * dot(d, n) * n;
        skip = leaving(hit, ng, d);
        o = offset_ray(p, dot(d, ng) < R(0) ? -ng : ng);
    }
    return colour;
}

kernel void render(global const real4 *spheres, global const int *sphere_mat, int n_spheres,
                   global const real4 *planes, global const int *plane_mat, int n_planes,
                   global const real4 *triangles, global const int *triangle_mat,
                   int n_triangles, global const real4 *materials, global const real4 *lights,
                   int n_lights, global const real4 *camera, int width, int height,
                   int max_depth, int spp_k, int shadows, global float *image) {
    int x = get_global_id(0);
    int y = get_global_id(1);
    if (x >= width || y >= height) return;

    Geometry g = {spheres,   sphere_mat,   n_spheres, planes, plane_mat,
                  n_planes, triangles, triangle_mat, n_triangles};
    real3 origin = camera[0].xyz;
    real3 forward = camera[1].xyz;
    real3 right = camera[2].xyz;
    real3 up = camera[3].xyz;
    real3 background = camera[4].xyz;
    real3 ambient = camera[5].xyz;

    // Average the k x k regular grid of samples, offsets (i + 0.5) / k
    real3 sum = (real3)(R(0));
    for (int sy = 0; sy < GRID; ++sy) {
        for (int sx = 0; sx < GRID; ++sx) {
            real u = R(2) * (x + (sx + R(0.5)) / GRID) / width - R(1);
            real w = R(1) - R(2) * (y + (sy + R(0.5)) / GRID) / height;
            real3 d = normalize(forward + u * right + w * up);
            sum += trace(&g, materials, lights, n_lights, background, ambient, origin, d,
                         max_depth, shadows);
        }
    }
    real3 c = sum / (GRID * GRID);
    size_t i = 3 * ((size_t)y * width + x);
    image[i] = (float)c.x;
    image[i + 1] = (float)c.y;
    image[i + 2] = (float)c.z;
}

/* Write the primitive hit by the ray through each pixel's centre, as
 * kind * 2^28 + index, or -1 for a miss (for the accuracy suite). */
kernel void primary_hits(global const real4 *spheres, global const int *sphere_mat, int n_spheres,
                         global const real4 *planes, global const int *plane_mat, int n_planes,
                         global const real4 *triangles, global const int *triangle_mat,
                         int n_triangles, global const real4 *camera, int width, int height,
                         global int *ids) {
    int x = get_global_id(0);
    int y = get_global_id(1);
    if (x >= width || y >= height) return;
    Geometry g = {spheres,   sphere_mat,   n_spheres, planes, plane_mat,
                  n_planes, triangles, triangle_mat, n_triangles};
    real u = R(2) * (x + R(0.5)) / width - R(1);
    real w = R(1) - R(2) * (y + R(0.5)) / height;
    real3 d = normalize(camera[1].xyz + u * camera[2].xyz + w * camera[3].xyz);
    Skip none = {KIND_NONE, -1, 0};
    Hit hit = nearest_hit(&g, camera[0].xyz, d, T_FAR, none);
    ids[(size_t)y * width + x] = hit.kind == KIND_NONE ? -1 : (hit.kind << 28) + hit.index;
}
