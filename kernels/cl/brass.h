/* brass.h: the build switches and the scalar types of the Brass kernel.
 *
 * Every switch and constant below is a -D build option made by
 * kernels/program.py and kernels/abi.py from validated numbers (never scene
 * text):
 *
 *   BRASS_FP64      1: arithmetic in double (needs cl_khr_fp64), 0: float
 *   BRASS_ROBUST    1: stable sphere roots, camera-relative data, identity
 *                   exclusion and ulp offsets for secondary rays;
 *                   0: the textbook forms with a fixed epsilon (for comparison)
 *   HAS_SPHERES, HAS_PLANES, HAS_TRIANGLES, HAS_ELLIPSOIDS
 *                   object kinds present in the scene (an ellipsoid: a
 *                   sphere under a transform)
 *   HAS_NORMALS     1: some triangles carry vertex normals (smooth shading)
 *   HAS_INSTANCES   1: some meshes share a shape (instances, instances.h)
 *   SHADOWS         1: cast shadow rays
 *   MAX_DEPTH       mirror bounces after the primary hit (0 ... 16)
 *   SPP_K           k, the side of the k x k sample grid (1 ... 16)
 *   MANY_LIGHTS     0: the scene has at most one light (loop compiled out)
 *   LANES           rays per work-item: 16 (fp32) or 8 (fp64) packets, or 1
 *   BLOCK_W, BLOCK_H  the pixel block of a work-item (BLOCK_W * BLOCK_H = LANES)
 *   BRUTE_FORCE     1: test every primitive, no BVH (the "plain" baseline)
 *   KIND_*, HIT_KIND_SHIFT, SHADOW_EPSILON, NAIVE_T_MIN, OFFSET_ULPS, BVH_LEAF
 *                   the constants the host shares (kernels/abi.py)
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
// arguments (named max_depth, spp_k and shadows); a specialised one fixes
// them, so the compiler folds them away.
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

#if BRASS_ROBUST
// Nearest-root threshold: with identity exclusion no epsilon is needed.
#define T_MIN R(0)
#else
#define T_MIN R(NAIVE_T_MIN)
#endif

#endif /* BRASS_H */
