"""A bounding volume hierarchy over spheres or triangles, built on the host.

One builder at every size, HLBVH-style (Morton order below, SAH on top),
vectorised in numpy with a Python loop per tree level, none per node or
primitive:

1. **Morton order.**  The primitives are sorted along a 63-bit Morton curve
   of their centroids.
2. **Radix splits.**  Top down, every node is a run of that order and is
   split where its codes' highest differing bit changes (found for all the
   nodes of a level with one ``searchsorted``), so that each child is a
   cell of the implicit octree; a run of equal codes is halved.  A node of
   at most ``leaf_size`` primitives is a leaf.
3. **SAH on top.**  The radix nodes of at most ``CLUSTER`` primitives whose
   parents are larger are the *clusters*; the radix nodes above them are
   replaced by a binned-SAH tree over the clusters' boxes (``BINS`` bins on
   each axis, all the open nodes of a level at once).  The cuts near the
   root decide most of a ray's work and the clusters are few, so full SAH is
   affordable there; below, the octree cells cost one search per node.

Depth is bounded: the kernel's traversal stack (``BVH_STACK`` in
``kernels/cl/intersect.h``) holds one entry per level, so a split that
would let a subtree grow deeper than ``MAX_DEPTH`` halves its node instead,
and where the SAH top would still come out too deep (only for contrived
inputs) the radix tree is used alone, its own guard keeping it in bounds.

The kernel's leaf test takes ``LEAF_SIZE`` from here (``kernels.abi``).
``BUILDER_VERSION`` changes whenever the trees built change (the geometry
cache keys on it).

Node 0 is the root; the top tree's interior nodes come first, then the
radix nodes level by level, so that siblings lie side by side.  Each
node's ``link``:

* ``link[i] = (first, count)`` with ``count > 0``: a leaf of primitives
  ``order[first : first + count]`` (``order`` is the Morton order, and the
  leaves tile it);
* ``link[i] = (left, -right)``: an interior node with two children (the root
  is never a child, so ``right >= 1`` and the sign tells the kinds apart).

Boxes are computed in float64 and, for a float32 kernel, rounded outwards
(:func:`outward`), so that no hit is lost to rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BUILDER_VERSION", "LEAF_SIZE", "MAX_DEPTH", "Bvh", "build_bvh", "outward", "sah_cost"]

BUILDER_VERSION = 2
LEAF_SIZE = 4
# Radix nodes up to this size become the top-level SAH's items
CLUSTER = 512
BINS = 16
# Below the kernel's BVH_STACK (64), with room to spare
MAX_DEPTH = 56


@dataclass
class Bvh:
    order: np.ndarray  # (n,) primitive index for each leaf slot
    lo: np.ndarray  # (nodes, 3) float64
    hi: np.ndarray  # (nodes, 3) float64
    link: np.ndarray  # (nodes, 2) int32, see the module docstring


def _spread(v: np.ndarray) -> np.ndarray:
    """Insert two zero bits between the bits of 21-bit integers (uint64)."""
    v = v & np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    return (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)


# _spread of every 11-bit integer: two table look-ups spread a 21-bit one
_SPREAD11 = _spread(np.arange(2048, dtype=np.uint64))


def _morton(points: np.ndarray) -> np.ndarray:
    """63-bit Morton codes of points (n, 3), 21 bits per axis over their bounds."""
    p = np.ascontiguousarray(points.T)  # rows: numpy reduces a (n, 3) array's columns slowly
    lo, hi = p.min(axis=1), p.max(axis=1)
    scale = (2**21 - 1) / np.where(hi > lo, hi - lo, 1.0)
    code = np.zeros(p.shape[1], np.uint64)
    for axis in range(3):
        x = p[axis] - lo[axis]
        x *= scale[axis]
        q = np.clip(x, 0, 2**21 - 1, out=x).astype(np.int64)
        spread = _SPREAD11[q & 2047] | (_SPREAD11[q >> 11] << np.uint64(33))
        code |= spread << np.uint64(2 - axis)
    return code


def _ceil_log2(x: np.ndarray) -> np.ndarray:
    return np.ceil(np.log2(np.maximum(x, 1))).astype(np.int64)


def _ranges(first: np.ndarray, count: np.ndarray) -> np.ndarray:
    """The concatenation of ``arange(f, f + c)`` for each pair, without a loop."""
    starts = np.cumsum(count) - count
    return np.arange(count.sum()) - np.repeat(starts - first, count)


def _half_area(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Half the surface area of boxes with corners ``lo``, ``hi`` (..., 3)."""
    d = hi - lo
    return d[..., 0] * d[..., 1] + d[..., 1] * d[..., 2] + d[..., 2] * d[..., 0]


@dataclass
class _Level:
    """One level of the radix tree, its nodes in Morton order.

    Node j holds Morton slots ``first[j] : first[j] + count[j]``; it is
    interior where ``inner[j]``, and the children of the interior nodes, each
    left then right, make up the next level in that order.
    """

    first: np.ndarray
    count: np.ndarray
    inner: np.ndarray
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None
    height: np.ndarray | None = None


def _radix_split(codes: np.ndarray, a: np.ndarray, m: np.ndarray, depth: int, leaf_size: int):
    """Where to split runs ``a : a + m`` of sorted ``codes`` (offsets from ``a``).

    At the first code with the run's highest differing bit set; a run of
    equal codes, or a split that would let the subtree grow deeper than
    ``MAX_DEPTH``, is halved.  Precondition: every run is longer than ``leaf_size``.
    """
    ca, cb = codes[a], codes[a + m - 1]
    x = ca ^ cb
    for shift in (1, 2, 4, 8, 16, 32):  # smear the highest set bit downwards
        x |= x >> np.uint64(shift)
    bit = np.maximum(np.bitwise_count(x), 1).astype(np.uint64) - np.uint64(1)
    # The run shares the bits above ``bit``; the first code with ``bit`` set
    split = np.searchsorted(codes, (ca >> bit | np.uint64(1)) << bit) - a
    larger = np.maximum(split, m - split)
    deep = depth + 1 + _ceil_log2(-(-larger // leaf_size)) > MAX_DEPTH
    # Halved at a multiple of leaf_size, so that the leaves below come out full
    half = leaf_size * -(-m // (2 * leaf_size))
    return np.where((x == 0) | deep, half, split)


def _radix(codes: np.ndarray, leaf_size: int) -> list[_Level]:
    """The radix tree over sorted Morton ``codes``, level by level, leaves of <= leaf_size."""
    first, count = np.zeros(1, np.int64), np.array([len(codes)], np.int64)
    levels = []
    while True:
        inner = count > leaf_size
        levels.append(_Level(first, count, inner))
        if not inner.any():
            return levels
        a, m = first[inner], count[inner]
        split = _radix_split(codes, a, m, len(levels) - 1, leaf_size)
        first = np.stack([a, a + split], axis=1).ravel()
        count = np.stack([split, m - split], axis=1).ravel()


def _fit(levels: list[_Level], lo: np.ndarray, hi: np.ndarray) -> None:
    """Each node's box (over Morton-sorted bounds ``lo``, ``hi``) and height."""
    leaf_first = [lv.first[~lv.inner] for lv in levels]
    firsts = np.concatenate(leaf_first)
    o = np.argsort(firsts, kind="stable")
    # Sorted by first slot, the leaves tile the Morton order: one reduceat each way
    leaf_lo, leaf_hi = np.empty((len(o), 3)), np.empty((len(o), 3))
    leaf_lo[o] = np.minimum.reduceat(lo, firsts[o], axis=0)
    leaf_hi[o] = np.maximum.reduceat(hi, firsts[o], axis=0)
    cuts = np.cumsum([len(f) for f in leaf_first])[:-1]
    below = None
    for lv, llo, lhi in reversed(list(zip(levels, np.split(leaf_lo, cuts), np.split(leaf_hi, cuts),
                                          strict=True))):  # fmt: skip
        lv.lo, lv.hi = np.empty((len(lv.first), 3)), np.empty((len(lv.first), 3))
        lv.height = np.zeros(len(lv.first), np.int64)
        lv.lo[~lv.inner], lv.hi[~lv.inner] = llo, lhi
        if below is not None:
            lv.lo[lv.inner] = np.minimum(below.lo[0::2], below.lo[1::2])
            lv.hi[lv.inner] = np.maximum(below.hi[0::2], below.hi[1::2])
            lv.height[lv.inner] = 1 + np.maximum(below.height[0::2], below.height[1::2])
        below = lv


def _bin_costs(lo, hi, cent, seg, cmin, scale, k):
    """SAH cost (k, 3, BINS - 1) of each cut of each node on each axis, and the bins.

    Items ``lo``, ``hi``, ``cent`` (c, 3) belong to node ``seg``; a cut with an
    empty side costs infinity.
    """
    bins = np.minimum(((cent - cmin[seg]) * scale[seg]).astype(np.int64), BINS - 1)
    cost = np.full((k, 3, BINS - 1), np.inf)
    for axis in range(3):
        key = seg * BINS + bins[:, axis]
        cnt = np.bincount(key, minlength=k * BINS).reshape(k, BINS)
        blo, bhi = np.full((3, k * BINS), np.inf), np.full((3, k * BINS), -np.inf)
        for d in range(3):  # column by column: numpy's 1-d ufunc.at is the fast one
            np.minimum.at(blo[d], key, lo[:, d])
            np.maximum.at(bhi[d], key, hi[:, d])
        blo, bhi = blo.T.reshape(k, BINS, 3), bhi.T.reshape(k, BINS, 3)
        llo, lhi = np.minimum.accumulate(blo, axis=1), np.maximum.accumulate(bhi, axis=1)
        rlo = np.minimum.accumulate(blo[:, ::-1], axis=1)[:, ::-1]
        rhi = np.maximum.accumulate(bhi[:, ::-1], axis=1)[:, ::-1]
        lcnt = np.cumsum(cnt, axis=1)[:, :-1]
        rcnt = cnt.sum(axis=1)[:, None] - lcnt
        with np.errstate(invalid="ignore"):
            c = (_half_area(llo[:, :-1], lhi[:, :-1]) * lcnt
                 + _half_area(rlo[:, 1:], rhi[:, 1:]) * rcnt)  # fmt: skip
        cost[:, axis] = np.where((lcnt > 0) & (rcnt > 0), c, np.inf)
    return cost, bins


def _sah_top(lo: np.ndarray, hi: np.ndarray, height: np.ndarray):
    """A binned-SAH tree over c >= 2 items with boxes ``lo``, ``hi`` (c, 3), one item a leaf.

    ``height`` is the height of each item's own subtree, for the depth guard.
    Returns (kid, item, depth) in creation order, node 0 the root: an interior
    node's children ``kid[i]``; a leaf's ``kid[i] = (-1, -1)`` and its ``item[i]``.
    """
    c = len(lo)
    cent = (lo + hi) * 0.5
    perm = np.arange(c)
    kid = np.full((2 * c - 1, 2), -1, np.int64)
    item, depth = np.full(2 * c - 1, -1, np.int64), np.zeros(2 * c - 1, np.int64)
    ids, first, count = np.zeros(1, np.int64), np.zeros(1, np.int64), np.array([c])
    nodes, level, below = 1, 0, int(height.max())
    while len(ids):
        one = count == 1
        item[ids[one]] = perm[first[one]]
        ids, first, count = ids[~one], first[~one], count[~one]
        k = len(ids)
        if not k:
            break
        pos = _ranges(first, count)
        its, seg = perm[pos], np.repeat(np.arange(k), count)
        offsets = np.cumsum(count) - count
        cmin = np.minimum.reduceat(cent[its], offsets, axis=0)
        extent = np.maximum.reduceat(cent[its], offsets, axis=0) - cmin
        scale = np.where(extent > 0, BINS / np.where(extent > 0, extent, 1.0), 0.0)
        cost, bins = _bin_costs(lo[its], hi[its], cent[its], seg, cmin, scale, k)
        best = np.argmin(cost.reshape(k, -1), axis=1)
        axis, cut = best // (BINS - 1), best % (BINS - 1)
        side = (bins[np.arange(len(its)), axis[seg]] > cut[seg]).astype(np.int64)
        nleft = count - np.bincount(seg, weights=side, minlength=k).astype(np.int64)
        deep = level + 1 + _ceil_log2(np.maximum(nleft, count - nleft)) + below > MAX_DEPTH
        halve = ~np.isfinite(cost.reshape(k, -1)[np.arange(k), best]) | deep
        if halve.any():
            # The lower half of the centroids along the longest axis goes left
            along = cent[its, np.argmax(extent, axis=1)[seg]]
            o = np.lexsort((along, seg))
            rank = np.empty(len(its), np.int64)
            rank[o] = np.arange(len(its)) - offsets[seg[o]]
            side = np.where(halve[seg], rank >= (count // 2)[seg], side)
            nleft = np.where(halve, count // 2, nleft)
        perm[pos] = its[np.lexsort((side, seg))]
        left_ids = nodes + 2 * np.arange(k)
        nodes += 2 * k
        kid[ids, 0], kid[ids, 1] = left_ids, left_ids + 1
        depth[left_ids] = depth[left_ids + 1] = level + 1
        ids = np.stack([left_ids, left_ids + 1], axis=1).ravel()
        first = np.stack([first, first + nleft], axis=1).ravel()
        count = np.stack([nleft, count - nleft], axis=1).ravel()
        level += 1
    return kid[:nodes], item[:nodes], depth[:nodes]


def _clusters(levels: list[_Level]) -> list[np.ndarray]:
    """Per level, the clusters: nodes of at most ``CLUSTER`` primitives with larger parents."""
    out = [levels[0].count <= CLUSTER]
    for up, lv in zip(levels, levels[1:], strict=False):
        out.append((lv.count <= CLUSTER) & (np.repeat(up.count[up.inner], 2) > CLUSTER))
    return out


def _top(levels: list[_Level], clusters: list[np.ndarray], cluster_id: np.ndarray):
    """The SAH tree over the clusters: (links, lo, hi) of its interior nodes, root first.

    ``cluster_id`` is each cluster's node number in the final tree; None where
    the tree would be deeper than ``MAX_DEPTH``.
    """
    lo = np.concatenate([lv.lo[c] for lv, c in zip(levels, clusters, strict=True)])
    hi = np.concatenate([lv.hi[c] for lv, c in zip(levels, clusters, strict=True)])
    height = np.concatenate([lv.height[c] for lv, c in zip(levels, clusters, strict=True)])
    kid, item, depth = _sah_top(lo, hi, height)
    leaf = item >= 0
    if (depth[leaf] + height[item[leaf]]).max() > MAX_DEPTH:
        return None
    inner = np.flatnonzero(~leaf)
    ref = np.where(leaf, cluster_id[np.maximum(item, 0)], np.cumsum(~leaf) - 1)
    link = np.stack([ref[kid[inner, 0]], -ref[kid[inner, 1]]], axis=1)
    # Boxes upwards, the deepest interior nodes first (their children are made after them)
    nlo, nhi = np.empty((len(kid), 3)), np.empty((len(kid), 3))
    nlo[leaf], nhi[leaf] = lo[item[leaf]], hi[item[leaf]]
    for d in range(int(depth.max()), -1, -1):
        ids = inner[depth[inner] == d]
        nlo[ids] = np.minimum(nlo[kid[ids, 0]], nlo[kid[ids, 1]])
        nhi[ids] = np.maximum(nhi[kid[ids, 0]], nhi[kid[ids, 1]])
    return link, nlo[inner], nhi[inner]


def _assemble(levels: list[_Level], order: np.ndarray) -> Bvh:
    """The Bvh: an SAH tree over the clusters on top of the radix levels below them.

    Its nodes: the top tree's interior nodes first (root 0), then the kept
    radix nodes level by level (siblings side by side).  Leaves keep their
    Morton slots, so ``order`` is the Morton order.  Without clusters below
    the root, or where the top tree would be too deep, the radix tree alone.
    """
    clusters = _clusters(levels)
    if not clusters[0][0]:
        kept = [clusters[0]]
        for up, c in zip(levels, clusters[1:], strict=False):
            kept.append(np.repeat(kept[-1][up.inner], 2) | c)
        base = int(sum(c.sum() for c in clusters)) - 1  # a binary tree's interior nodes
        ids = _new_ids(kept, base)
        cluster_id = np.concatenate([i[c] for i, c in zip(ids, clusters, strict=True)])
        top = _top(levels, clusters, cluster_id)
        if top is not None:
            return _joined(levels, order, kept, ids, top)
    kept = [np.ones(len(lv.first), bool) for lv in levels]
    return _joined(levels, order, kept, _new_ids(kept, 0), None)


def _joined(levels, order, kept, ids, top) -> Bvh:
    """The top tree's (links, lo, hi), if any, then the ``kept`` radix nodes numbered ``ids``."""
    links, los, his = ([], [], []) if top is None else ([top[0]], [top[1]], [top[2]])
    for n, (lv, kp) in enumerate(zip(levels, kept, strict=True)):
        link = np.empty((len(lv.first), 2), np.int64)
        link[~lv.inner, 0], link[~lv.inner, 1] = lv.first[~lv.inner], lv.count[~lv.inner]
        if lv.inner.any():
            link[lv.inner, 0], link[lv.inner, 1] = ids[n + 1][0::2], -ids[n + 1][1::2]
        links.append(link[kp])
        los.append(lv.lo[kp])
        his.append(lv.hi[kp])
    return Bvh(order.astype(np.int32), np.concatenate(los), np.concatenate(his),
               np.concatenate(links).astype(np.int32))  # fmt: skip


def _new_ids(kept: list[np.ndarray], base: int) -> list[np.ndarray]:
    """Per level, each kept node's number (from ``base``, in level order), -1 elsewhere."""
    out, start = [], base
    for kp in kept:
        ids = np.full(len(kp), -1, np.int64)
        ids[kp] = start + np.arange(int(kp.sum()))
        start += int(kp.sum())
        out.append(ids)
    return out


def build_bvh(lo: np.ndarray, hi: np.ndarray, leaf_size: int = LEAF_SIZE) -> Bvh:
    """Build over primitives with bounds ``lo``, ``hi`` (each (n, 3) float64, lo <= hi)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if len(lo) == 0:
        return Bvh(np.zeros(0, np.int32), np.zeros((0, 3)), np.zeros((0, 3)),
                   np.zeros((0, 2), np.int32))  # fmt: skip
    codes = _morton((lo + hi) * 0.5)
    order = np.argsort(codes, kind="stable")
    codes = codes[order]
    slo, shi = np.take(lo, order, axis=0), np.take(hi, order, axis=0)
    levels = _radix(codes, leaf_size)
    _fit(levels, slo, shi)
    return _assemble(levels, order)


def sah_cost(tree: Bvh) -> float:
    """The tree's surface-area cost: expected node visits plus primitive tests per ray.

    Each node's half area over the root's (the chance that a ray through the
    root enters it), times 1 for an interior node and its count for a leaf.
    """
    if not len(tree.link):
        return 0.0
    area = _half_area(tree.lo, tree.hi)
    leaf = tree.link[:, 1] > 0
    weight = np.where(leaf, tree.link[:, 1], 1)
    return float((area * weight).sum() / area[0]) if area[0] > 0 else float(weight.sum())


def outward(lo: np.ndarray, hi: np.ndarray, dtype) -> tuple[np.ndarray, np.ndarray]:
    """Round boxes to ``dtype`` so that they still contain the float64 boxes."""
    lo_r = lo.astype(dtype)
    hi_r = hi.astype(dtype)
    lo_r = np.where(lo_r > lo, np.nextafter(lo_r, dtype(-np.inf)), lo_r)
    hi_r = np.where(hi_r < hi, np.nextafter(hi_r, dtype(np.inf)), hi_r)
    return lo_r, hi_r
