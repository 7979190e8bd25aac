"""The BVH builder: valid trees at every size, degenerate inputs, determinism, quality.

The images the trees give are checked against the float64 reference by the
render tests (tests/kernels/test_render.py and the others build every BVH
through ``kernels.bvh.build_bvh``).
"""

from __future__ import annotations

import numpy as np
import pytest

from kernels.bvh import BUILDER_VERSION, LEAF_SIZE, MAX_DEPTH, Bvh, build_bvh, outward, sah_cost


def check_tree(tree: Bvh, lo: np.ndarray, hi: np.ndarray, max_depth: int = MAX_DEPTH) -> int:
    """Assert that ``tree`` is a valid BVH over the boxes; returns its depth."""
    n, total = len(lo), len(tree.link)
    assert total >= 1 and tree.lo.shape == tree.hi.shape == (total, 3)
    assert tree.order.dtype == np.int32 and tree.link.dtype == np.int32
    assert np.array_equal(np.sort(tree.order), np.arange(n)), "order is not a permutation"
    leaf = tree.link[:, 1] > 0
    first, count = tree.link[leaf, 0], tree.link[leaf, 1]
    assert count.max() <= LEAF_SIZE
    # The leaves tile the slots 0..n-1: each primitive in exactly one leaf
    o = np.argsort(first)
    assert first[o][0] == 0 and np.array_equal(first[o][1:], (first + count)[o][:-1])
    assert (first + count).max() == n
    # Every node but the root is the child of exactly one node: a tree from node 0
    inner = np.flatnonzero(~leaf)
    left, right = tree.link[inner, 0], -tree.link[inner, 1]
    kids = np.concatenate([left, right])
    assert np.array_equal(np.sort(kids), np.arange(1, total))
    for kid in (left, right):
        assert (tree.lo[kid] >= tree.lo[inner]).all() and (tree.hi[kid] <= tree.hi[inner]).all()
    # Each leaf box holds its primitives, also as the float32 kernel sees it
    slot_leaf = np.repeat(np.flatnonzero(leaf), count)
    slots = np.concatenate([np.arange(f, f + c) for f, c in zip(first, count, strict=True)])
    prim = tree.order[slots]
    assert (tree.lo[slot_leaf] <= lo[prim]).all() and (tree.hi[slot_leaf] >= hi[prim]).all()
    blo, bhi = outward(tree.lo, tree.hi, np.float32)
    assert (blo[slot_leaf] <= lo[prim]).all() and (bhi[slot_leaf] >= hi[prim]).all()
    # Depth: the kernel's traversal stack holds one entry per level
    depth = np.zeros(total, np.int64)
    for _ in range(max_depth + 1):
        new = depth.copy()
        new[left], new[right] = depth[inner] + 1, depth[inner] + 1
        if np.array_equal(new, depth):
            break
        depth = new
    assert depth.max() <= max_depth
    return int(depth.max())


def random_boxes(n: int, seed: int = 1, offset: float = 0.0, size: float = 0.02):
    rng = np.random.default_rng(seed)
    centre = rng.uniform(-1, 1, (n, 3)) + offset
    half = rng.uniform(0, size, (n, 3))
    return centre - half, centre + half


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 17, 512, 513, 1000, 20_000])
def test_valid_tree_at_every_size(n):
    lo, hi = random_boxes(n)
    check_tree(build_bvh(lo, hi), lo, hi)


def test_empty_input_gives_the_empty_tree():
    tree = build_bvh(np.zeros((0, 3)), np.zeros((0, 3)))
    assert len(tree.order) == len(tree.link) == len(tree.lo) == 0


def test_triangles_of_a_surface():
    """Thin boxes on a sphere, as a mesh gives them (enough for the SAH top level)."""
    rng = np.random.default_rng(3)
    v = rng.normal(size=(30_000, 3, 3))
    v /= np.linalg.norm(v, axis=2, keepdims=True)
    v = v[:, :1] + 0.01 * (v - v[:, :1])
    lo, hi = v.min(axis=1), v.max(axis=1)
    check_tree(build_bvh(lo, hi), lo, hi)


@pytest.mark.parametrize("n", [2, 5, 1000, 5000])
def test_all_primitives_at_one_point(n):
    lo = np.full((n, 3), 0.25)
    hi = lo + 0.5
    tree = build_bvh(lo, hi)
    check_tree(tree, lo, hi)
    # Equal centroids are halved: the tree stays balanced
    assert len(tree.link) <= 2 * (-(-n // LEAF_SIZE))


def test_collinear_centroids():
    t = np.random.default_rng(5).uniform(0, 10, 3000)
    c = np.stack([t, 2 * t + 1, -t], axis=1)
    lo, hi = c - 0.01, c + 0.01
    check_tree(build_bvh(lo, hi), lo, hi)


def test_huge_coordinates_far_from_the_origin():
    lo, hi = random_boxes(5000, seed=7, offset=1e5, size=1e-3)
    check_tree(build_bvh(lo, hi), lo, hi)


def test_depth_bounded_for_exponentially_spread_primitives():
    """Each split peels off one primitive (Morton bits and SAH alike): the guard halves."""
    k = np.arange(3000, dtype=np.float64)
    c = np.stack([1.02**k, 1.02 ** (k / 2), np.zeros_like(k)], axis=1)
    lo, hi = c - 1e-9 * c, c + 1e-9 * c
    check_tree(build_bvh(lo, hi), lo, hi)


@pytest.mark.parametrize("max_depth", [13, 14])
def test_depth_guard_halves_where_the_tree_would_grow_too_deep(monkeypatch, max_depth):
    """20 000 primitives need 13 levels of full leaves: the guards must make do with 13-14."""
    import kernels.bvh

    monkeypatch.setattr(kernels.bvh, "MAX_DEPTH", max_depth)
    lo, hi = random_boxes(20_000)
    assert check_tree(build_bvh(lo, hi), lo, hi, max_depth) <= max_depth


def test_same_input_same_tree_bit_for_bit():
    lo, hi = random_boxes(5000, seed=11)
    a, b = build_bvh(lo, hi), build_bvh(lo.copy(), hi.copy())
    for name in ("order", "lo", "hi", "link"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_builder_version_is_an_int():
    assert isinstance(BUILDER_VERSION, int) and BUILDER_VERSION >= 1


def median_tree(lo: np.ndarray, hi: np.ndarray) -> Bvh:
    """A plain recursive median split on the longest centroid axis (the yardstick)."""
    centre = (lo + hi) * 0.5
    order, node_lo, node_hi, link = np.arange(len(lo)), [], [], []
    stack = [(0, len(lo), -1)]
    while stack:
        start, end, parent = stack.pop()
        if parent >= 0:
            link[parent][1] = -len(link)
        idx = order[start:end]
        node_lo.append(lo[idx].min(axis=0))
        node_hi.append(hi[idx].max(axis=0))
        if end - start <= LEAF_SIZE:
            link.append([start, end - start])
            continue
        c = centre[idx]
        axis, mid = int(np.argmax(np.ptp(c, axis=0))), (end - start) // 2
        order[start:end] = idx[np.argsort(c[:, axis], kind="stable")]
        link.append([len(link) + 1, 0])
        stack += [(start + mid, end, len(link) - 1), (start, start + mid, -1)]
    return Bvh(order.astype(np.int32), np.array(node_lo), np.array(node_hi),
               np.array(link, np.int32))  # fmt: skip


def test_sah_cost_below_the_median_split():
    """Clustered spheres of mixed sizes: SAH-like cuts beat halving the count."""
    rng = np.random.default_rng(13)
    centres = rng.uniform(-10, 10, (40, 3))
    c = centres[rng.integers(0, 40, 8000)] + rng.normal(0, 0.3, (8000, 3))
    r = rng.uniform(0.01, 0.1, (8000, 1))
    lo, hi = c - r, c + r
    tree, yardstick = build_bvh(lo, hi), median_tree(lo, hi)
    check_tree(yardstick, lo, hi)
    assert sah_cost(tree) < sah_cost(yardstick)


def test_benchmark_tables_old_and_new_side_by_side(capsys):
    """benchmarks/bvh_build, build side only: a row per builder, the new tree the cheapest."""
    import subprocess

    from benchmarks.bvh_build import OLD_COMMIT, ROOT, main

    # The old builders come from git history (absent from a shallow clone)
    found = subprocess.run(["git", "cat-file", "-e", f"{OLD_COMMIT}^{{commit}}"], cwd=ROOT,
                           capture_output=True).returncode == 0  # fmt: skip
    if not found:
        pytest.skip(f"commit {OLD_COMMIT[:7]} (the old builders) is not in this checkout")

    main(["--sizes", "1280", "--spheres", "500", "--runs", "1", "--no-render"])
    rows = [line.split("|") for line in capsys.readouterr().out.splitlines()
            if line.startswith("| icosphere") or line.startswith("| random")]  # fmt: skip
    assert [r[3].strip() for r in rows] == ["new", "morton", "median"] * 2
    for table in (rows[:3], rows[3:]):
        sah = {r[3].strip(): float(r[8]) for r in table}
        assert sah["new"] < sah["morton"] and sah["new"] < 1.05 * sah["median"]
