"""Embree 4 through embreex: first hits of a world mesh, the meshes benchmark's peer
(``benchmarks/meshes.py``)."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

__all__ = ["Embree"]


class Embree:
    """One embreex scene over a world mesh; ``hits`` on ``threads`` Python threads."""

    def __init__(self, triangles: np.ndarray, threads: int = 2):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        t = time.perf_counter()
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self.scene, np.ascontiguousarray(triangles, dtype=np.float32))
        one = np.zeros((1, 3), np.float32)
        self.scene.run(one, one + np.float32([0, 0, 1]))  # commits: builds its BVH
        self.build_seconds = time.perf_counter() - t
        self.pool = ThreadPoolExecutor(threads)
        self.threads = threads

    def hits(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Triangle index of the first hit of each ray, −1 for none."""
        parts = np.array_split(np.arange(len(o)), self.threads)
        runs = self.pool.map(lambda p: self.scene.run(o[p[0] : p[-1] + 1], d[p[0] : p[-1] + 1]),
                             parts)  # fmt: skip
        return np.concatenate(list(runs)).astype(np.int64)

    def close(self) -> None:
        self.pool.shutdown()
