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

Nodes are numbered depth first: node 0 is the root and each left child
comes right after its parent (the kernel walks left first, so a subtree's
nodes lie together in memory).  Each node's ``link``:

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


# A node as one float64 row: lo, hi, link (exact as float64: |link| < 2^53), so
# that numbering the nodes depth first moves each node with one row copy
ROW = 8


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
    # (k, ROW) by _fit: box lo, box hi, then room for the link (see _ROW_*)
    rows: np.ndarray | None = None
    height: np.ndarray | None = None

    @property
    def lo(self) -> np.ndarray:
        return self.rows[:, 0:3]

    @property
    def hi(self) -> np.ndarray:
        return self.rows[:, 3:6]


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


def _fit(levels: list[_Level], lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Each node's box (over Morton-sorted bounds ``lo``, ``hi``) and height.

    Returns ``rank`` (n + 1): at each leaf's first slot, the number of leaves
    before it in the Morton order (``rank[n]`` all of them).
    """
    leaf_first = [lv.first[~lv.inner] for lv in levels]
    firsts = np.concatenate(leaf_first)
    o = np.argsort(firsts, kind="stable")
    rank = np.zeros(len(lo) + 1, np.int64)
    rank[firsts[o]], rank[-1] = np.arange(len(o)), len(o)
    # Sorted by first slot, the leaves tile the Morton order: one reduceat each way
    leaf_lo, leaf_hi = np.empty((len(o), 3)), np.empty((len(o), 3))
    leaf_lo[o] = np.minimum.reduceat(lo, firsts[o], axis=0)
    leaf_hi[o] = np.maximum.reduceat(hi, firsts[o], axis=0)
    cuts = np.cumsum([len(f) for f in leaf_first])[:-1]
    below = None
    for lv, llo, lhi in reversed(list(zip(levels, np.split(leaf_lo, cuts), np.split(leaf_hi, cuts),
                                          strict=True))):  # fmt: skip
        lv.rows = np.empty((len(lv.first), ROW))
        lv.height = np.zeros(len(lv.first), np.int64)
        inner, leaf = np.flatnonzero(lv.inner), np.flatnonzero(~lv.inner)
        lv.rows[leaf, 0:3], lv.rows[leaf, 3:6] = llo, lhi
        if below is not None:
            lv.rows[inner, 0:3] = np.minimum(below.lo[0::2], below.lo[1::2])
            lv.rows[inner, 3:6] = np.maximum(below.hi[0::2], below.hi[1::2])
            lv.height[inner] = 1 + np.maximum(below.height[0::2], below.height[1::2])
        below = lv
    return rank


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


def _top(levels: list[_Level], clusters: list[np.ndarray], leaves: np.ndarray):
    """The SAH tree over the clusters, or None where it would be deeper than ``MAX_DEPTH``.

    ``leaves`` is each cluster's leaf count.  Returns the interior nodes'
    (pre, lo, hi, right child's pre) and each cluster's (depth, leaves to its
    left, right turns), the terms of :func:`_preorder`, in the final tree.
    """
    lo = np.concatenate([lv.lo[c] for lv, c in zip(levels, clusters, strict=True)])
    hi = np.concatenate([lv.hi[c] for lv, c in zip(levels, clusters, strict=True)])
    height = np.concatenate([lv.height[c] for lv, c in zip(levels, clusters, strict=True)])
    kid, item, depth = _sah_top(lo, hi, height)
    leaf = item >= 0
    if (depth[leaf] + height[item[leaf]]).max() > MAX_DEPTH:
        return None
    inner = np.flatnonzero(~leaf)
    # Upwards, the deepest first (children are made after their parents): boxes, leaf counts
    nlo, nhi = np.empty((len(kid), 3)), np.empty((len(kid), 3))
    nlo[leaf], nhi[leaf] = lo[item[leaf]], hi[item[leaf]]
    count = np.zeros(len(kid), np.int64)
    count[leaf] = leaves[item[leaf]]
    by_depth = [inner[depth[inner] == d] for d in range(int(depth.max()) + 1)]
    for ids in reversed(by_depth):
        left, right = kid[ids, 0], kid[ids, 1]
        nlo[ids], nhi[ids] = np.minimum(nlo[left], nlo[right]), np.maximum(nhi[left], nhi[right])
        count[ids] = count[left] + count[right]
    # Downwards: leaves to the left and right turns on the way
    before, turns = np.zeros(len(kid), np.int64), np.zeros(len(kid), np.int64)
    for ids in by_depth:
        left, right = kid[ids, 0], kid[ids, 1]
        before[left], before[right] = before[ids], before[ids] + count[left]
        turns[left], turns[right] = turns[ids], turns[ids] + 1
    pre = _preorder(depth, before, turns)
    cl = np.empty((len(lo), 3), np.int64)
    cl[item[leaf]] = np.stack([depth[leaf], before[leaf], turns[leaf]], axis=1)
    return (pre[inner], nlo[inner], nhi[inner], pre[kid[inner, 1]]), cl


def _preorder(depth, before, turns):
    """A node's depth-first number from its depth, the leaves left of it and its right turns.

    Before a node come its ``depth`` ancestors and the subtrees left of its
    path, one per right turn: full binary trees holding ``before`` leaves in
    all, so ``2 * before - turns`` nodes.
    """
    return depth + 2 * before - turns


def _assemble(levels: list[_Level], order: np.ndarray, rank: np.ndarray) -> Bvh:
    """The Bvh: an SAH tree over the clusters on top of the radix levels below them.

    Numbered depth first (each left child right after its parent), in one
    pass down the levels with :func:`_preorder`.  Leaves keep their Morton
    slots, so ``order`` is the Morton order.  Without clusters below the
    root, or where the top tree would be too deep, the radix tree alone (its
    root taken as the one cluster).
    """
    clusters = _clusters(levels)
    top = None
    if not clusters[0][0]:
        first = np.concatenate([lv.first[c] for lv, c in zip(levels, clusters, strict=True)])
        count = np.concatenate([lv.count[c] for lv, c in zip(levels, clusters, strict=True)])
        top = _top(levels, clusters, rank[first + count] - rank[first])
    if top is None:
        clusters = [np.zeros(len(lv.first), bool) for lv in levels]
        clusters[0][0] = True
        first, cl, inner = np.zeros(1, np.int64), np.zeros((1, 3), np.int64), None
    else:
        inner, cl = top
    out = np.empty((2 * int(rank[-1]) - 1, ROW))  # a full binary tree over the leaves
    if inner is not None:
        out[inner[0]] = np.concatenate([inner[1], inner[2], (inner[0] + 1)[:, None],
                                        -inner[3][:, None]], axis=1)  # fmt: skip
    _radix_nodes(levels, clusters, cl, rank, out)
    # lo and hi stay views of the rows: the callers round them to the kernel's type anyway
    return Bvh(order.astype(np.int32), out[:, 0:3], out[:, 3:6], out[:, 6:8].astype(np.int32))


def _radix_nodes(levels, clusters, cl, rank, out) -> None:
    """Write the radix nodes at and below the clusters into ``out`` (rows, depth first).

    ``cl`` is each cluster's (depth, leaves to its left, right turns) in the
    final tree; a node below it adds its own from the cluster down.
    """
    owner, turns = np.full(1, -1, np.int64), np.zeros(1, np.int64)
    shift = np.zeros((0, 3), np.int64)
    for n, (lv, c) in enumerate(zip(levels, clusters, strict=True)):
        if n:
            up = levels[n - 1]
            owner = np.repeat(owner[up.inner], 2)
            turns = np.repeat(turns[up.inner], 2) + np.tile([0, 1], int(up.inner.sum()))
        k = int(c.sum())
        if k:
            owner[c] = len(shift) + np.arange(k)
            # Per cluster: what its terms add to those a node below it counts itself
            mine = cl[len(shift) : len(shift) + k] - np.stack(
                [np.full(k, n), rank[lv.first[c]], turns[c]], axis=1)  # fmt: skip
            shift = np.vstack([shift, mine])
        kept = owner >= 0
        if not kept.any():
            continue
        # The left child of each interior node: its primitive count
        lcount = levels[n + 1].count[0::2] if n + 1 < len(levels) else np.zeros(0, np.int64)
        if kept.all():
            rows, first, count, inner, own, turn = (lv.rows, lv.first, lv.count, lv.inner,
                                                    owner, turns)  # fmt: skip
        else:
            rows, first, count, inner = (
                lv.rows[kept],
                lv.first[kept],
                lv.count[kept],
                lv.inner[kept],
            )
            own, turn, lcount = owner[kept], turns[kept], lcount[kept[lv.inner]]
        pre = _preorder(n + shift[own, 0], rank[first] + shift[own, 1], turn + shift[own, 2])
        # A leaf: its slots; an interior node: the left child next, the right one
        # after the left's subtree (2 * its leaves - 1 nodes)
        rows[:, 6] = np.where(inner, pre + 1, first)
        rows[:, 7] = count
        at = first[inner]
        rows[inner, 7] = -(pre[inner] + 2 * (rank[at + lcount] - rank[at]))
        out[pre] = rows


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
    return _assemble(levels, order, _fit(levels, slo, shi))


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
