/* instances.h: the walk over instances of shared shapes (HAS_INSTANCES),
 * included by intersect.h after the single-level traversal it builds on.
 *
 * An instance is three rows (A^-1 | b) and an int4 (root node, material,
 * first triangle, count) of its shape (kernels/instancing.py); the rays are
 * mapped into its object space (the same t) and walk the shape's BVH there.
 */
#ifndef BRASS_INSTANCES_H
#define BRASS_INSTANCES_H

#if HAS_INSTANCES
/* Test the rays against instance k: mapped into its object space, its
 * shape's BVH walked (or, brute force, every triangle of it). */
inline void hit_instance(const Geometry *g, int k, HitV *hit, v3 o, v3 d, SkipV skip,
                         int any_hit, rmask *occluded) {
    v3 oo, dd;
    map_ray(g->instances[3 * k], g->instances[3 * k + 1], g->instances[3 * k + 2], o, d, &oo, &dd);
    int4 info = g->instance_info[k];
    realv zero = SPLAT(0);
    if (BRUTE_FORCE) {
        for (int j = info.z; j < info.z + info.w; ++j)
            hit_primitive(g, KIND_SHAPE, hit, oo, dd, zero, zero, j, skip, k, info.y);
        if (any_hit) retire(hit, occluded);
    } else {
        traverse(g, KIND_SHAPE, info.x, k, info.y, hit, oo, dd, slab_inverse(dd), zero, zero,
                 skip, any_hit, occluded);
    }
}

/* Walk the top-level BVH over the instances (world space), each instance
 * whose box a live lane enters tested by hit_instance. */
inline void traverse_instances(const Geometry *g, HitV *hit, v3 o, v3 d, v3 inv, SkipV skip,
                               int any_hit, rmask *occluded) {
    if (BRUTE_FORCE) {
        for (int k = 0; k < g->n_instances; ++k) {
            hit_instance(g, k, hit, o, d, skip, any_hit, occluded);
            if (any_hit && !ANY(hit->t > SPLAT(0))) return;
        }
        return;
    }
    int stack[BVH_STACK];
    int sp = 0, node = 0;
    for (;;) {
        if (enters(g->instance_box, node, o, inv, hit->t)) {
            int2 l = g->instance_link[node];
            if (l.y < 0) {
                stack[sp++] = -l.y;
                node = l.x;
                continue;
            }
            for (int k = l.x; k < l.x + l.y; ++k) {
                hit_instance(g, k, hit, o, d, skip, any_hit, occluded);
                if (any_hit && !ANY(hit->t > SPLAT(0))) return;
            }
        }
        if (sp == 0) break;
        node = stack[--sp];
    }
}
#endif

#endif /* BRASS_INSTANCES_H */
