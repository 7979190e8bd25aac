"""A bounding volume hierarchy over spheres or triangles, built on the host.

Median split on the longest axis of the centroids' bounds, leaves of at most
``LEAF_SIZE`` primitives, flattened depth-first so that an interior node's
left child follows it and its right child is named by index (the layout
``trace.cl`` walks).  Boxes are computed in float64 and, for a float32
kernel, rounded outwards, so that no hit is lost to rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LEAF_SIZE", "Bvh", "build_bvh", "outward"]

LEAF_SIZE = 4
MAX_DEPTH = 60  # the kernel's stack holds 64 entries


@dataclass
class Bvh:
    order: np.ndarray  # (n,) primitive index for each leaf slot
    lo: np.ndarray  # (nodes, 3) float64
    hi: np.ndarray  # (nodes, 3) float64
    link: np.ndarray  # (nodes, 2) int32: (right child, 0) or (first, count)

    @property
    def boxes(self) -> np.ndarray:
        """(2 * nodes, 4): lo, hi per node, for the kernel."""
        out = np.zeros((2 * len(self.lo), 4))
        out[0::2, :3], out[1::2, :3] = self.lo, self.hi
        return out


def build_bvh(lo: np.ndarray, hi: np.ndarray, leaf_size: int = LEAF_SIZE) -> Bvh:
    """Build over primitives with bounds ``lo``, ``hi`` (each (n, 3) float64)."""
    n = len(lo)
    if n == 0:
        return Bvh(np.zeros(0, np.int32), np.zeros((0, 3)), np.zeros((0, 3)),
                   np.zeros((0, 2), np.int32))  # fmt: skip
    centre = (lo + hi) * 0.5
    order = np.arange(n)
    node_lo, node_hi, link = [], [], []
    # Each entry: (start, end, parent slot to patch with this node's index or -1, depth)
    stack = [(0, n, -1, 0)]
    while stack:
        start, end, parent, depth = stack.pop()
        index = len(link)
        if parent >= 0:
            link[parent][0] = index
        idx = order[start:end]
        node_lo.append(lo[idx].min(axis=0))
        node_hi.append(hi[idx].max(axis=0))
        count = end - start
        c = centre[idx]
        extent = c.max(axis=0) - c.min(axis=0)
        if count <= leaf_size or depth >= MAX_DEPTH or not extent.any():
            link.append([start, count])
            continue
        # Split at the median of the longest axis
        axis = int(np.argmax(extent))
        mid = count // 2
        part = np.argpartition(c[:, axis], mid)
        order[start:end] = idx[part]
        link.append([0, 0])
        # Right child first onto the stack, so that the left one is built next
        stack.append((start + mid, end, index, depth + 1))
        stack.append((start, start + mid, -1, depth + 1))
    return Bvh(order.astype(np.int32), np.array(node_lo), np.array(node_hi),
               np.array(link, dtype=np.int32))  # fmt: skip


def outward(lo: np.ndarray, hi: np.ndarray, dtype) -> tuple[np.ndarray, np.ndarray]:
    """Round boxes to ``dtype`` so that they still contain the float64 boxes."""
    lo_r = lo.astype(dtype)
    hi_r = hi.astype(dtype)
    lo_r = np.where(lo_r > lo, np.nextafter(lo_r, dtype(-np.inf)), lo_r)
    hi_r = np.where(hi_r < hi, np.nextafter(hi_r, dtype(np.inf)), hi_r)
    return lo_r, hi_r
