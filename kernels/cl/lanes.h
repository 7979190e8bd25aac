/* lanes.h: the lane type, LANES rays side by side in structure-of-arrays form.
 *
 * PoCL does not vectorise the work-item loop of a one-pixel kernel (the
 * nearest-hit search is no reduction its vectoriser knows), so the kernel
 * traces LANES rays per work-item in explicit vector types: 16 floats or 8
 * doubles fill one AVX-512 register.  Every lane follows its own ray;
 * control flow is per packet, and lanes that are done are masked.
 * LANES = 1 is the same code on scalars (the "plain" baseline).
 *
 * Masks (rmask, intv) are true where nonzero.  The integrator combines them
 * only through & and |, and uses ANY, SEL and NOT for the rest, because a
 * vector comparison gives -1 for true and a scalar one 1.
 */
#ifndef BRASS_LANES_H
#define BRASS_LANES_H

#include "brass.h"

#if BLOCK_W * BLOCK_H != LANES
#error "a work-item's block must hold LANES pixels"
#endif

#if LANES == 1
typedef real realv;
typedef int rmask;  // what comparing two realv gives
typedef int intv;
#define VN(f) f  // the builtin f for realv's width (as_int, convert_long, ...)
#define ANY(m) ((m) != 0)
#define SEL(a, b, m) ((m) ? (b) : (a))
#define NOT(m) (!(m))
#define FIRST(v) (v)
#define VSTORE(v, p) (*(p) = (v))
#define VLOAD(p) (*(p))
#define LANE_X ((realv)(0))
#define LANE_Y ((realv)(0))
#else
#define ANY(m) any(m)
#define SEL(a, b, m) select(a, b, m)
#define NOT(m) (~(m))
#define FIRST(v) ((v).s0)
#if BRASS_FP64
#if LANES != 8
#error "fp64 packets have 8 lanes"
#endif
typedef double8 realv;
typedef long8 rmask;
typedef int8 intv;
#define VN(f) f##8
#define VSTORE(v, p) vstore8(v, 0, p)
#define VLOAD(p) vload8(0, p)
#define LANE_X ((realv)(0, 1, 2, 3, 0, 1, 2, 3))
#define LANE_Y ((realv)(0, 0, 0, 0, 1, 1, 1, 1))
#else
#if LANES != 16
#error "fp32 packets have 16 lanes"
#endif
typedef float16 realv;
typedef int16 rmask;
typedef int16 intv;
#define VN(f) f##16
#define VSTORE(v, p) vstore16(v, 0, p)
#define VLOAD(p) vload16(0, p)
#define LANE_X ((realv)(0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3, 0, 1, 2, 3))
#define LANE_Y ((realv)(0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3))
#endif
#endif

// Masks between realv's comparison type and intv's
#if BRASS_FP64 && LANES > 1
#define IMASK(m) convert_int8(m)
#define RMASK(m) convert_long8(m)
#else
#define IMASK(m) (m)
#define RMASK(m) (m)
#endif

#define SPLAT(x) ((realv)(x))
#define ALL_LANES ((rmask)(-1))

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
    return v3_make(SEL(a.x, b.x, m), SEL(a.y, b.y, m), SEL(a.z, b.z, m));
}

#endif /* BRASS_LANES_H */
