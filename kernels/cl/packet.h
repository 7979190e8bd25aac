/* packet.h: packets of LANES rays in structure-of-arrays vector types.
 *
 * PoCL does not vectorise the work-item loop of a one-pixel kernel (the
 * nearest-hit search is no reduction its vectoriser knows), so the kernel
 * computes LANES pixels per work-item in explicit vector types: 16 floats
 * or 8 doubles fill one AVX-512 register.  Every lane follows its own ray;
 * control flow is per packet, and lanes that are done are masked.
 *
 * Build options (validated integers, see kernels/program.py) beyond brass.h:
 *   LANES   16 (fp32) or 8 (fp64)
 */
#ifndef BRASS_PACKET_H
#define BRASS_PACKET_H

#include "brass.h"

#if BRASS_FP64
#if LANES != 8
#error "fp64 packets have 8 lanes"
#endif
typedef double8 realv;
typedef long8 rmask;  // what comparing two realv gives
typedef int8 intv;
#define IMASK(m) convert_int8(m)
#define RMASK(m) convert_long8(m)
#define TO_REAL(v) convert_double8(v)
#define TO_FLOAT(v) convert_float8(v)
#define VLOAD(p) vload8(0, p)
#define VSTORE(v, p) vstore8(v, 0, p)
#define VLOADI(p) vload8(0, p)
#define VSTOREI(v, p) vstore8(v, 0, p)
#define BLOCK_W 4
#define BLOCK_H 2
#else
#if LANES != 16
#error "fp32 packets have 16 lanes"
#endif
typedef float16 realv;
typedef int16 rmask;
typedef int16 intv;
#define IMASK(m) (m)
#define RMASK(m) (m)
#define TO_REAL(v) convert_float16(v)
#define TO_FLOAT(v) (v)
#define VLOAD(p) vload16(0, p)
#define VSTORE(v, p) vstore16(v, 0, p)
#define VLOADI(p) vload16(0, p)
#define VSTOREI(v, p) vstore16(v, 0, p)
#define BLOCK_W 4
#define BLOCK_H 4
#endif

#define SPLAT(x) ((realv)(x))

typedef struct {
    realv x, y, z;
} v3;

inline v3 v3_make(realv x, realv y, realv z) {
    v3 r = {x, y, z};
    return r;
}
inline v3 v3_splat(real3 a) { return v3_make(SPLAT(a.x), SPLAT(a.y), SPLAT(a.z)); }
inline v3 v3_add(v3 a, v3 b) { return v3_make(a.x + b.x, a.y + b.y, a.z + b.z); }
inline v3 v3_sub(v3 a, v3 b) { return v3_make(a.x - b.x, a.y - b.y, a.z - b.z); }
inline v3 v3_subs(v3 a, real3 b) { return v3_make(a.x - b.x, a.y - b.y, a.z - b.z); }
inline v3 v3_scale(v3 a, realv s) { return v3_make(a.x * s, a.y * s, a.z * s); }
inline v3 v3_neg(v3 a) { return v3_make(-a.x, -a.y, -a.z); }
inline realv v3_dot(v3 a, v3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline realv v3_dots(v3 a, real3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline v3 v3_cross_s(v3 a, real3 b) {
    return v3_make(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x);
}
inline v3 v3_mad(v3 a, realv s, v3 b) {  // a * s + b
    // NOTE: fma, not mad: mad may round arbitrarily (its accuracy is implementation-defined)
    return v3_make(fma(a.x, s, b.x), fma(a.y, s, b.y), fma(a.z, s, b.z));
}
inline v3 v3_normalize(v3 a) { return v3_scale(a, SPLAT(1) / sqrt(v3_dot(a, a))); }
inline v3 v3_select(v3 a, v3 b, rmask m) {
    return v3_make(select(a.x, b.x, m), select(a.y, b.y, m), select(a.z, b.z, m));
}

/* Nearest hit per lane.  NOTE: a lane with t <= 0 is inactive: every
 * candidate t > T_MIN fails t < hit.t there. */
typedef struct {
    realv t;
    intv kind;
    intv index;
    intv mat;             // material of the primitive hit
    realv gx, gy, gz, gw;  // sphere: centre, radius; plane, triangle: unit normal n, n.(a point)
} HitV;

/* Record a hit where ok: the primitive's identity, material and normal data.
 * NOTE: shadow queries never read mat and g*, so inlining drops their selects. */
inline void keep(HitV *hit, rmask ok, realv t, int kind, int i, int mat, real4 geo) {
    intv iok = IMASK(ok);
    hit->t = select(hit->t, t, ok);
    hit->kind = select(hit->kind, (intv)(kind), iok);
    hit->index = select(hit->index, (intv)(i), iok);
    hit->mat = select(hit->mat, (intv)(mat), iok);
    hit->gx = select(hit->gx, SPLAT(geo.x), ok);
    hit->gy = select(hit->gy, SPLAT(geo.y), ok);
    hit->gz = select(hit->gz, SPLAT(geo.z), ok);
    hit->gw = select(hit->gw, SPLAT(geo.w), ok);
}

/* The primitive each lane's ray leaves (see Skip in brass.h). */
typedef struct {
    intv kind;
    intv index;
    intv far_only;
} SkipV;

/* Intersect a packet with one sphere and keep the nearer hits; a = d.d and
 * inv_a = 1 / a are the caller's, shared by every sphere. */
inline void hit_sphere(HitV *hit, v3 o, v3 d, realv a, realv inv_a, real4 s, int i, int mat,
                       SkipV skip) {
    v3 f = v3_subs(o, s.xyz);
    real r = s.w;
#if BRASS_ROBUST
    // Compute the discriminant as r^2 - |f - (f.d / d.d) d|^2 (Ray Tracing Gems, ch. 7)
    realv b = -v3_dot(f, d);
    v3 l = v3_mad(d, b * inv_a, f);
    realv disc = r * r - v3_dot(l, l);
    rmask valid = disc >= SPLAT(0);
    if (!any(valid)) return;
    realv c = v3_dot(f, f) - r * r;
    // Take the root without cancellation first; sgn(0) must not be OpenCL's sign(0) = 0
    // (copysign never yields 0: a ray from the centre gets the roots -r, r)
    realv q = b + copysign(sqrt(a * fmax(disc, SPLAT(0))), b);
    realv t0 = c / q;
    realv t1 = q * inv_a;
    // A lane leaving this sphere's inside may hit only the far root; its outside, nothing
    intv self = (skip.kind == KIND_SPHERE) & (skip.index == i);
    rmask only_far = RMASK(self & (skip.far_only != 0));
    valid &= ~RMASK(self & (skip.far_only == 0));
#else
    // Solve the textbook quadratic b^2 - 4ac, assuming |d| = 1
    realv b = R(2) * v3_dot(f, d);
    realv c = v3_dot(f, f) - r * r;
    realv disc = b * b - R(4) * c;
    rmask valid = disc >= SPLAT(0);
    if (!any(valid)) return;
    realv sq = sqrt(fmax(disc, SPLAT(0)));
    realv t0 = (-b - sq) * R(0.5);
    realv t1 = (-b + sq) * R(0.5);
    rmask only_far = (rmask)(0);
#endif
    realv tn = fmin(t0, t1);
    realv tf = fmax(t0, t1);
    realv t = select(tn, tf, only_far | (tn <= SPLAT(T_MIN)));
    rmask ok = valid & (t > SPLAT(T_MIN)) & (t < hit->t);
    keep(hit, ok, t, KIND_SPHERE, i, mat, s);
}

/* Intersect a packet with one two-sided plane through p with unit normal n. */
inline void hit_plane(HitV *hit, v3 o, v3 d, real3 p, real3 n, int i, int mat, SkipV skip) {
    realv denom = v3_dots(d, n);
    realv t = (dot(p, n) - v3_dots(o, n)) / denom;
    rmask ok = (denom != SPLAT(0)) & (t > SPLAT(T_MIN)) & (t < hit->t);
#if BRASS_ROBUST
    ok &= ~RMASK((skip.kind == KIND_PLANE) & (skip.index == i));
#endif
    keep(hit, ok, t, KIND_PLANE, i, mat, (real4)(n, dot(p, n)));
}

/* Intersect a packet with one two-sided triangle v0, v0 + e1, v0 + e2 (Moller-Trumbore);
 * the w components carry its unit normal. */
inline void hit_triangle(HitV *hit, v3 o, v3 d, real4 v0w, real4 e1w, real4 e2w, int i, int mat,
                         SkipV skip) {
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
    ok &= ~RMASK((skip.kind == KIND_TRIANGLE) & (skip.index == i));
#endif
    real3 n = (real3)(v0w.w, e1w.w, e2w.w);
    keep(hit, ok, t, KIND_TRIANGLE, i, mat, (real4)(n, dot(n, v0)));
}

/* Move each lane's point off its surface along ng (unit length, turned to
 * the side the new ray leaves from) by a few ulps of its own magnitude
 * (Ray Tracing Gems, ch. 6, Waechter & Binder; offset_ray and OFFSET_ULPS in brass.h). */
inline realv offset_c(realv p, realv n) {
#if BRASS_FP64
    long8 of = convert_long8((double)OFFSET_ULPS * n);
    long8 pi = as_long8(p);
    realv moved = as_double8(pi + select(of, -of, pi < 0));
    return select(moved, p + n * (1.0 / 1099511627776.0), fabs(p) < 1.0 / 32.0);
#else
    int16 of = convert_int16((float)OFFSET_ULPS * n);
    int16 pi = as_int16(p);
    realv moved = as_float16(pi + select(of, -of, pi < 0));
    return select(moved, p + n * (1.0f / 65536.0f), fabs(p) < 1.0f / 32.0f);
#endif
}

inline v3 offset_packet(v3 p, v3 ng) {
#if BRASS_ROBUST
    return v3_make(offset_c(p.x, ng.x), offset_c(p.y, ng.y), offset_c(p.z, ng.z));
#else
    return p;
#endif
}

#endif /* BRASS_PACKET_H */
