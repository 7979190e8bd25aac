/* brass.h: types and geometry shared by the Brass kernels.
 *
 * Every feature switch below is a build option made by kernels/program.py
 * from validated integers (never scene text):
 *
 *   BRASS_FP64      1: arithmetic in double (needs cl_khr_fp64), 0: float
 *   BRASS_ROBUST    1: stable sphere roots, camera-relative data, identity
 *                   exclusion and ulp offsets for secondary rays;
 *                   0: the textbook forms with a fixed epsilon (for comparison)
 *   HAS_SPHERES, HAS_PLANES, HAS_TRIANGLES   object kinds present in the scene
 *   SHADOWS         1: cast shadow rays
 *   MAX_DEPTH       mirror bounces after the primary hit (0 ... 16)
 *   SPP_K           k, the side of the k x k sample grid (1 ... 16)
 *   MANY_LIGHTS     0: the scene has at most one light (loop compiled out)
 */
#ifndef BRASS_H
#define BRASS_H

#if BRASS_FP64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double real;
typedef double3 real3;
typedef double4 real4;
#define R(x) ((double)(x))
#define T_FAR DBL_MAX
#define REAL_MIN DBL_MIN
#else
typedef float real;
typedef float3 real3;
typedef float4 real4;
#define R(x) ((float)(x))
// NOTE: a finite sentinel, not INFINITY, so that the comparisons stay
// defined under -cl-fast-relaxed-math (finite-math-only).
#define T_FAR FLT_MAX
#define REAL_MIN FLT_MIN
#endif

// A generic build leaves depth, samples and shadows to the kernel's
// arguments (named max_depth, spp_k and shadows in every kernel); a
// specialised one fixes them, so the compiler folds them away.
#ifdef MAX_DEPTH
#define DEPTH_LIMIT MAX_DEPTH
#else
#define DEPTH_LIMIT max_depth
#endif
#ifdef SPP_K
#define GRID SPP_K
#else
#define GRID spp_k
#endif
#ifdef SHADOWS
#define CAST_SHADOWS SHADOWS
#else
#define CAST_SHADOWS shadows
#endif

// The light loop's bound: a scene with at most one light (MANY_LIGHTS 0)
// gets a loop of at most one trip, which the compiler unrolls away.
#if MANY_LIGHTS
#define LIGHT_COUNT(n) (n)
#else
#define LIGHT_COUNT(n) min((n), 1)
#endif

// Kinds of primitive, for the hit record.
#define KIND_NONE 0
#define KIND_SPHERE 1
#define KIND_PLANE 2
#define KIND_TRIANGLE 3

// The primitive a secondary ray leaves: it may not hit that primitive again,
// except a sphere left from its inside, whose far root it may still hit.
typedef struct {
    int kind;
    int index;
    int far_only;
} Skip;

typedef struct {
    real t;
    int kind;
    int index;
} Hit;

#if BRASS_ROBUST
// Nearest-root threshold: with identity exclusion no epsilon is needed.
#define T_MIN R(0)
#else
// The textbook fixed epsilon, in scene units.
#define T_MIN R(1e-4)
#endif

inline int skipped(const Skip skip, int kind, int index) {
#if BRASS_ROBUST
    return skip.kind == kind && skip.index == index;
#else
    return 0;
#endif
}

/* Intersect a ray with a sphere; return the ray parameter of the nearest
 * admissible root, or T_FAR.  NOTE: d need not have unit length. */
inline real intersect_sphere(real3 o, real3 d, real4 sphere, int only_far) {
    real3 f = o - sphere.xyz;
    real r = sphere.w;
#if BRASS_ROBUST
    // Compute the discriminant as r^2 - |f - (f.d / d.d) d|^2 (Ray Tracing Gems, ch. 7)
    real a = dot(d, d);
    real b = -dot(f, d);
    real3 l = f + (b / a) * d;
    real disc = r * r - dot(l, l);
    if (disc < R(0)) return T_FAR;
    real c = dot(f, f) - r * r;
    // Take the root without cancellation first; sgn(0) must be +1, not OpenCL's 0
    real q = b + (b >= R(0) ? R(1) : R(-1)) * sqrt(a * disc);
    real t0 = c / q;
    real t1 = q / a;
#else
    // Solve the textbook quadratic b^2 - 4ac, assuming |d| = 1
    real b = R(2) * dot(f, d);
    real c = dot(f, f) - r * r;
    real disc = b * b - R(4) * c;
    if (disc < R(0)) return T_FAR;
    real s = sqrt(disc);
    real t0 = (-b - s) * R(0.5);
    real t1 = (-b + s) * R(0.5);
#endif
    real tn = fmin(t0, t1);
    real tf = fmax(t0, t1);
    // A NaN root (tangent ray from the centre) fails every comparison below
    if (!only_far && tn > T_MIN) return tn;
    if (tf > T_MIN) return tf;
    return T_FAR;
}

/* Intersect a ray with a two-sided plane through p with unit normal n. */
inline real intersect_plane(real3 o, real3 d, real3 p, real3 n) {
    real denom = dot(d, n);
    if (denom == R(0)) return T_FAR;
    real t = dot(p - o, n) / denom;
    return t > T_MIN ? t : T_FAR;
}

/* Intersect a ray with a two-sided triangle v0, v0 + e1, v0 + e2
 * (Moller-Trumbore). */
inline real intersect_triangle(real3 o, real3 d, real3 v0, real3 e1, real3 e2) {
    real3 p = cross(d, e2);
    real det = dot(e1, p);
    if (det == R(0)) return T_FAR;
    real inv = R(1) / det;
    real3 s = o - v0;
    real u = dot(s, p) * inv;
    if (u < R(0) || u > R(1)) return T_FAR;
    real3 q = cross(s, e1);
    real v = dot(d, q) * inv;
    if (v < R(0) || u + v > R(1)) return T_FAR;
    real t = dot(e2, q) * inv;
    return t > T_MIN ? t : T_FAR;
}

/* Ulps per unit of normal that offset_ray moves a point.  Waechter & Binder
 * use 256, for hit points from any intersector.  Here a ray never hits the
 * primitive it leaves (identity), planes' and triangles' hit points are
 * snapped onto their plane (a few ulps off), spheres' come from the stable
 * roots (a few ulps): the offset only has to clear another surface through
 * the same point.  256 ulps are 0.25 units at 10^4 from the camera, which
 * shifted reflections and shadows by that much (4 % of pixels beyond 2/255
 * on the hard case "telephoto 1e4"; 0.07 % with 16; no acne on coincident
 * surfaces seen from 10^4 down to 4; benchmarks/hard_cases.py). */
#define OFFSET_ULPS 16

/* Move a point off its surface along the geometric normal ng (turned to the
 * side the new ray leaves from) by a few ulps of its own magnitude, so that
 * a neighbouring surface through the same point is not hit at t ~ 0
 * (Ray Tracing Gems, ch. 6, Waechter & Binder).  NOTE: ng has unit length. */
inline real3 offset_ray(real3 p, real3 ng) {
#if BRASS_ROBUST
#if BRASS_FP64
    const double origin = 1.0 / 32.0, float_scale = 1.0 / 1099511627776.0,
                 int_scale = OFFSET_ULPS;
    long3 of = convert_long3(int_scale * ng);
    double3 pi = as_double3(as_long3(p) + select(of, -of, as_long3(p) < 0));
#else
    const float origin = 1.0f / 32.0f, float_scale = 1.0f / 65536.0f, int_scale = OFFSET_ULPS;
    int3 of = convert_int3(int_scale * ng);
    float3 pi = as_float3(as_int3(p) + select(of, -of, as_int3(p) < 0));
#endif
    real3 near = p + float_scale * ng;
    return select(pi, near, fabs(p) < origin);
#else
    return p;
#endif
}

/* max(0, cos(r, v))^n with max(0, x)^0 = 1, r and v of any length.
 * NOTE: the robust variant takes a cosine near 1 through
 * sin^2 = |r x v|^2 / (|r|^2 |v|^2) and log1p, since r.v rounds to a
 * multiple of 2^-24 there and the power multiplies that error by n
 * (154/255 at n = 10^6); the naive variant keeps pow(max(0, r.v), n). */
inline real phong_specular(real3 r, real3 v, real n) {
#if BRASS_ROBUST
    if (n == R(0)) return R(1);
    real rrvv = dot(r, r) * dot(v, v);
    real x = dot(r, v);
    if (x <= R(0)) return R(0);
    if (x * x <= R(0.25) * rrvv) return pow(x * rsqrt(rrvv), n);
    real3 c = cross(r, v);
    real s2 = fmin(dot(c, c) / rrvv, R(0.75));
    return exp(R(0.5) * n * log1p(-s2));
#else
    return pow(fmax(dot(r, v), R(0)), n);
#endif
}

#endif /* BRASS_H */
