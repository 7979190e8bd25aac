"""The speed benchmark's scaling path at a tiny size, without peers (``renderer`` from
tests/conftest.py)."""

from __future__ import annotations

import math

from benchmarks import speed


def _finite_positive(x) -> bool:
    return x is not None and math.isfinite(x) and x > 0


def test_object_scaling_tiny(renderer, tmp_path):
    rows = speed.scaling_objects(renderer, (1, 10), 64, 36, runs=1, log=lambda *a: None)
    assert [r["n"] for r in rows] == [1, 10]
    for r in rows:
        assert all(_finite_positive(r[k]) for k in ("render", "kernel", "bvh"))
        assert r["pov_trace"] is None  # no peers asked for
        assert r["render"] >= r["kernel"]
    table = speed.objects_table(rows)
    assert len(table) == 2 + len(rows)
    assert table[2].startswith("| 1 |") and table[3].startswith("| 10 |")

    res = speed.scaling_resolution(renderer, (0.0023,), runs=1, log=lambda *a: None)
    assert {r["scene"] for r in res} == {"brass sphere", "100 spheres + shadows"}
    assert all(r["width"] * r["height"] > 0 and _finite_positive(r["kernel"]) for r in res)
    assert len(speed.resolution_table(res)) == 2 + len(res)

    png = speed.plot(rows, res, tmp_path / "scaling.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_targets_and_sizes():
    assert speed.size_for(2.0736) == (1920, 1080)
    w, h = speed.size_for(8)
    assert abs(w * h - 8e6) < 1e4 and abs(w / h - 16 / 9) < 1e-2
    head = speed.HeadToHead("brass sphere", 64, 36, kernel=[0.01], process=[0.2], pov_wall=[1.0])
    objects = [{"n": n, "kernel": 0.01 * n**0.2, "render": 0.02 * n**0.2, "width": 64,
                "height": 36} for n in (1, 100, 10_000)]  # fmt: skip
    lines = "\n".join(speed.targets([head], objects))
    assert "brass sphere kernel ≤ 12 ms | 10.0 ms | **PASS** | 10.0 ms | **PASS** |" in lines
    assert "0.20× (200 ms vs 1.00 s) | **PASS**" in lines
    assert "| 2.51× | **PASS** | — | **—** |" in lines  # no minima given
    assert "slope 0.20 | **PASS**" in lines
    head.kernel = [0.013, 0.011, 0.020]
    lines = "\n".join(speed.targets([head], objects))
    assert "| 13.0 ms | **MISS** | 11.0 ms | **PASS** |" in lines
