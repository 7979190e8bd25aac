"""A bounding volume hierarchy over spheres or triangles, built on the host.

Two builders, chosen by size so that the build stays a small part of the
render time (it is counted in it):

* up to ``MEDIAN_LIMIT`` primitives, a top-down median split on the longest
  axis of the centroids (a node at a time in Python, so its cost grows
  with the node count);
* above it, a vectorised Morton build: sort the primitives along a Morton
  curve of their centroids, cut the sorted list into leaves, then pair
  neighbouring nodes level by level up to the root (LBVH-style).  Its tree
  is traversed more slowly than the median split's, so it is used only
  where the median build would cost more than that.

The kernel's leaf test takes ``LEAF_SIZE`` from here (``kernels.abi``).

Node 0 is the root; each node's ``link``:

* ``link[i] = (first, count)`` with ``count > 0``: a leaf of primitives
  ``order[first : first + count]``;
* ``link[i] = (left, -right)``: an interior node with two children (the root
  is never a child, so ``right >= 1`` and the sign tells the kinds apart).

Boxes are computed in float64 and, for a float32 kernel, rounded outwards
(:func:`outward`), so that no hit is lost to rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BUILDER_VERSION", "LEAF_SIZE", "Bvh", "build_bvh", "outward"]

LEAF_SIZE = 4
MEDIAN_LIMIT = 1024
# Bumped with any change to the trees built: it keys cached BVHs (kernels/geocache.py)
BUILDER_VERSION = 1


@dataclass
class Bvh:
    order: np.ndarray  # (n,) primitive index for each leaf slot
    lo: np.ndarray  # (nodes, 3) float64
    hi: np.ndarray  # (nodes, 3) float64
    link: np.ndarray  # (nodes, 2) int32, see the module docstring


def _morton(points: np.ndarray) -> np.ndarray:
    """63-bit Morton codes of points (n, 3), 21 bits per axis over their bounds."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    span = np.where(hi > lo, hi - lo, 1.0)
    q = np.clip(((points - lo) / span * (2**21 - 1)).astype(np.uint64), 0, 2**21 - 1)

    def spread(v):
        # Insert two zero bits between the bits of a 21-bit integer
        v = v & np.uint64(0x1FFFFF)
        v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
        v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
        v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
        v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
        return (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)

    return (spread(q[:, 0]) << np.uint64(2)) | (spread(q[:, 1]) << np.uint64(1)) | spread(q[:, 2])


def build_bvh(lo: np.ndarray, hi: np.ndarray, leaf_size: int = LEAF_SIZE) -> Bvh:
    """Build over primitives with bounds ``lo``, ``hi`` (each (n, 3) float64)."""
    n = len(lo)
    if n == 0:
        return Bvh(np.zeros(0, np.int32), np.zeros((0, 3)), np.zeros((0, 3)),
                   np.zeros((0, 2), np.int32))  # fmt: skip
    if n <= MEDIAN_LIMIT:
        return build_median(lo, hi, leaf_size)
    return build_morton(lo, hi, leaf_size)


def build_median(lo: np.ndarray, hi: np.ndarray, leaf_size: int = LEAF_SIZE) -> Bvh:
    """Top-down median split on the longest centroid axis, depth-first layout."""
    n = len(lo)
    centre = (lo + hi) * 0.5
    order = np.arange(n)
    node_lo, node_hi, link = [], [], []
    # Each entry: (start, end, parent whose right child this is, or -1)
    stack = [(0, n, -1)]
    while stack:
        start, end, parent = stack.pop()
        index = len(link)
        if parent >= 0:
            link[parent][1] = -index
        idx = order[start:end]
        node_lo.append(lo[idx].min(axis=0))
        node_hi.append(hi[idx].max(axis=0))
        count = end - start
        c = centre[idx]
        extent = c.max(axis=0) - c.min(axis=0)
        if count <= leaf_size or not extent.any():
            link.append([start, count])
            continue
        # Split at the median of the longest axis; the left child comes next
        axis = int(np.argmax(extent))
        mid = count // 2
        order[start:end] = idx[np.argpartition(c[:, axis], mid)]
        link.append([index + 1, 0])
        stack.append((start + mid, end, index))
        stack.append((start, start + mid, -1))
    return Bvh(order.astype(np.int32), np.array(node_lo), np.array(node_hi),
               np.array(link, dtype=np.int32))  # fmt: skip


def build_morton(lo: np.ndarray, hi: np.ndarray, leaf_size: int = LEAF_SIZE) -> Bvh:
    """Morton sort, leaves of ``leaf_size``, neighbours paired level by level."""
    n = len(lo)
    order = np.argsort(_morton((lo + hi) * 0.5), kind="stable")
    slo, shi = lo[order], hi[order]

    # Cut the Morton-sorted primitives into leaves
    first = np.arange(0, n, leaf_size)
    count = np.minimum(leaf_size, n - first)
    cur_lo = np.minimum.reduceat(slo, first, axis=0)
    cur_hi = np.maximum.reduceat(shi, first, axis=0)
    all_lo, all_hi = [cur_lo], [cur_hi]
    links = [np.stack([first, count], axis=1)]
    current = np.arange(len(first))  # node ids (in creation order) of this level
    total = len(first)

    # Pair neighbours level by level; the odd node out moves up as it is
    while len(current) > 1:
        pairs = len(current) // 2
        up_lo = np.minimum(cur_lo[0 : 2 * pairs : 2], cur_lo[1 : 2 * pairs : 2])
        up_hi = np.maximum(cur_hi[0 : 2 * pairs : 2], cur_hi[1 : 2 * pairs : 2])
        all_lo.append(up_lo)
        all_hi.append(up_hi)
        links.append(np.stack([current[0 : 2 * pairs : 2], -current[1 : 2 * pairs : 2]], axis=1))
        up = total + np.arange(pairs)
        total += pairs
        if len(current) % 2:
            up = np.append(up, current[-1])
            up_lo = np.vstack([up_lo, cur_lo[-1:]])
            up_hi = np.vstack([up_hi, cur_hi[-1:]])
        current, cur_lo, cur_hi = up, up_lo, up_hi

    # Number the nodes backwards, so that the root (made last) is node 0
    lo_all = np.vstack(all_lo)[::-1]
    hi_all = np.vstack(all_hi)[::-1]
    link = np.vstack(links)[::-1].copy()
    inner = link[:, 1] < 0
    link[inner, 0] = total - 1 - link[inner, 0]
    link[inner, 1] = -(total - 1 + link[inner, 1])
    return Bvh(order.astype(np.int32), np.ascontiguousarray(lo_all),
               np.ascontiguousarray(hi_all), link.astype(np.int32))  # fmt: skip


def outward(lo: np.ndarray, hi: np.ndarray, dtype) -> tuple[np.ndarray, np.ndarray]:
    """Round boxes to ``dtype`` so that they still contain the float64 boxes."""
    lo_r = lo.astype(dtype)
    hi_r = hi.astype(dtype)
    lo_r = np.where(lo_r > lo, np.nextafter(lo_r, dtype(-np.inf)), lo_r)
    hi_r = np.where(hi_r < hi, np.nextafter(hi_r, dtype(np.inf)), hi_r)
    return lo_r, hi_r
