"""Prepared geometry kept between renders (kernels/geocache.py), on the real PoCL kernel.

A 20 480-face icosphere asset (PLY bytes made by trimesh), a real cache folder,
real processes for the concurrent writers.  A cache hit must give the image of
a cold render bit for bit: the entry holds exactly the arrays a cold render
makes, so any difference is a bug, not rounding.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os

import numpy as np
import pytest
import trimesh

from kernels import geocache
from kernels.geocache import DeviceShapes, GeometryCache, resolve_with_cache
from kernels.instancing import prepare_shape, shape_centre
from kernels.meshio import read_mesh
from kernels.meshresolve import mesh_arrays, resolve_meshes
from kernels.reference import render_reference
from kernels.render import Renderer
from kernels.scene import parse_scene
from tests.kernels.test_render import assert_close

SUBDIVISIONS = 5  # 20 480 faces


def ply_bytes(subdivisions: int = SUBDIVISIONS) -> bytes:
    return trimesh.creation.icosphere(subdivisions=subdivisions).export(file_type="ply")


PLY = ply_bytes()
ASSET = "sha256:" + hashlib.sha256(PLY).hexdigest()


def asset_scene(precision="fp32", copies=1, width=48, height=36, asset=ASSET) -> dict:
    objects = [
        {"type": "mesh", "asset": asset, "material": "brass",
         "transform": [[0.8, 0, 0, 1.2 * i - 0.6 * (copies - 1)], [0, 1.2, 0, 0], [0, 0, 0.8, 0]]}
        for i in range(copies)
    ]  # fmt: skip
    return {
        "version": 1,
        "camera": {"position": [0.3, 0.4, 4], "look_at": [0, 0, 0], "fov_y": 45,
                   "width": width, "height": height},
        "lights": [{"type": "point", "position": [3, 3, 6]}],
        "objects": objects,
        "render": {"shadows": True, "precision": precision},
    }  # fmt: skip


def resolved(doc: dict, cache: GeometryCache | None, reads: list | None = None):
    def assets(key):
        if reads is not None:
            reads.append(key)
        assert key == ASSET
        return PLY

    return resolve_with_cache(parse_scene(doc), cache, lambda s: resolve_meshes(s, assets=assets))


def sources(result) -> list[str]:
    return [g["source"] for g in result.stats["geometry"]]


@pytest.fixture
def cache(tmp_path):
    return GeometryCache(tmp_path / "geometry-cache", max_bytes=1 << 30)


def the_shape(real):
    arrays = mesh_arrays(read_mesh(PLY, "ply"), PLY)
    return arrays, shape_centre(arrays), prepare_shape(arrays, shape_centre(arrays), real)


@pytest.mark.parametrize("precision", ["fp32", "fp64"])
def test_a_cache_hit_renders_the_cold_image_bit_for_bit(cache, precision):
    """Cold (built), new renderer on a warm host cache, same renderer (device memory)."""
    doc = asset_scene(precision)
    cold = Renderer().render(resolved(doc, None))  # no cache at all
    assert sources(cold) == ["built"]
    filling = Renderer(geometry=cache).render(resolved(doc, cache))
    assert sources(filling) == ["built"]
    renderer = Renderer(geometry=cache)
    reads: list = []
    host = renderer.render(resolved(doc, cache, reads))
    device = renderer.render(resolved(doc, cache, reads))
    assert reads == []  # the mesh came from the cache: the asset was not read
    assert sources(host) == ["host"] and sources(device) == ["device"]
    for result in (filling, host, device):
        assert np.array_equal(result.image, cold.image)
    assert device.stats["geometry"][0]["triangles"] == 20480
    assert "instances=1" in device.stats["kernel"]


def test_a_prepared_asset_matches_the_reference(cache):
    """An asset used once is an instance about its box's centre: a file whose
    coordinates lie 2·10⁶ from their origin renders as sharply as one about it."""
    far = np.array([1e6, -2e6, 5e5])
    mesh = trimesh.creation.icosphere(subdivisions=2)
    mesh.apply_translation(far)
    small = mesh.export(file_type="ply")
    doc = asset_scene("fp32", width=40, height=30)
    doc["camera"]["position"] = list(far + [0.3, 0.4, 4])
    doc["camera"]["look_at"] = list(far)
    doc["lights"][0]["position"] = list(far + [3, 3, 6])
    del doc["objects"][0]["transform"]
    doc["objects"][0]["asset"] = asset = "sha256:" + hashlib.sha256(small).hexdigest()
    scene = resolve_meshes(parse_scene(doc), assets={asset: small}.__getitem__)
    result = Renderer(geometry=cache).render(scene)
    assert "instances=1" in result.stats["kernel"]
    err = np.abs(result.image.astype(np.float64) - render_reference(scene)).max(axis=2)
    nans = int((~np.isfinite(result.image)).sum())
    assert_close(scene, err, float((err > 2 / 255).mean()), nans)


def test_instances_of_an_asset_share_one_prepared_shape(cache):
    renderer = Renderer(geometry=cache)
    first = renderer.render(resolved(asset_scene(copies=3), cache))
    assert sources(first) == ["built"] and "instances=3" in first.stats["kernel"]
    again = renderer.render(resolved(asset_scene(copies=3), cache))
    assert sources(again) == ["device"]
    assert np.array_equal(first.image, again.image)


def test_two_assets_in_one_scene_join_like_a_cold_render(cache):
    """Two shapes in the shared arrays (links moved by the nodes before): cold, host, device."""
    other = ply_bytes(3)
    other_id = "sha256:" + hashlib.sha256(other).hexdigest()
    doc = asset_scene(copies=2)
    doc["objects"][1]["asset"] = other_id

    def scene():
        found = {ASSET: PLY, other_id: other}
        return resolve_with_cache(parse_scene(doc), cache,
                                  lambda s: resolve_meshes(s, assets=found.__getitem__))  # fmt: skip

    cold = Renderer().render(scene())
    Renderer(geometry=cache).render(scene())
    renderer = Renderer(geometry=cache)
    host, device = renderer.render(scene()), renderer.render(scene())
    assert sources(host) == ["host", "host"] and sources(device) == ["device", "device"]
    assert [g["triangles"] for g in device.stats["geometry"]] == [20480, 1280]
    assert np.array_equal(host.image, cold.image) and np.array_equal(device.image, cold.image)


def test_the_key_separates_precision_builder_and_code(cache, monkeypatch):
    arrays, centre, shape = the_shape(np.float32)
    assert cache.put_shape(ASSET, centre, np.float32, shape)
    hit = cache.shape(ASSET, centre, np.float32)
    assert hit is not None and np.array_equal(hit.triangles, shape.triangles)
    assert not hit.triangles.flags.writeable  # a view of the mapped file, not a copy
    assert cache.shape(ASSET, centre, np.float64) is None
    assert cache.shape("sha256:" + "1" * 64, centre, np.float32) is None
    monkeypatch.setattr(geocache, "BUILDER_VERSION", geocache.BUILDER_VERSION + 1)
    assert cache.shape(ASSET, centre, np.float32) is None
    monkeypatch.undo()
    assert cache.shape(ASSET, centre, np.float32) is not None
    # Other code that makes entries (the reader, the rows, the builder): other keys
    monkeypatch.setattr(geocache, "code_version", lambda: "another")
    assert cache.shape(ASSET, centre, np.float32) is None
    monkeypatch.undo()
    # File names are hashes: no part of the key reaches the folder
    names = os.listdir(cache.root)
    assert names and all(len(n) == 64 + len(".geo") and n.endswith(".geo") for n in names)


def test_least_recently_used_entries_are_evicted(tmp_path):
    arrays, centre, shape = the_shape(np.float32)
    entry = shape.nbytes + (1 << 16)
    cache = GeometryCache(tmp_path / "c", max_bytes=int(2.5 * entry))
    keys = ["sha256:" + c * 64 for c in "abc"]
    assert cache.put_shape(keys[0], centre, np.float32, shape)
    assert cache.put_shape(keys[1], centre, np.float32, shape)
    assert cache.shape(keys[0], centre, np.float32) is not None  # a, now the most recent
    assert cache.put_shape(keys[2], centre, np.float32, shape)  # evicts b
    assert len(os.listdir(cache.root)) == 2
    assert cache.shape(keys[1], centre, np.float32) is None
    assert cache.shape(keys[0], centre, np.float32) is not None
    assert cache.shape(keys[2], centre, np.float32) is not None
    # An entry larger than the whole budget is not stored (and evicts nothing)
    tiny = GeometryCache(tmp_path / "tiny", max_bytes=entry // 2)
    assert not tiny.put_shape(keys[0], centre, np.float32, shape)
    assert os.listdir(tiny.root) == []


def _damage(path, how: str) -> None:
    """Damage an entry; written as a new file (a mapping of the old one stays valid)."""
    data = bytearray(path.read_bytes())
    length = int.from_bytes(data[8:16], "little")
    if how == "truncated":
        data = data[: len(data) // 2]
    elif how == "empty":
        data = bytearray()
    elif how == "header":
        data[20:40] = b"\xff" * 20
    else:  # the index arrays far out of range, every size intact
        header = json.loads(bytes(data[16 : 16 + length]))
        start = -(-(16 + length) // 64) * 64
        for name, dtype, _, offset, nbytes in header["arrays"]:
            if name in ("links", "faces"):
                bad = np.full(nbytes // np.dtype(dtype).itemsize, 1 << 30, dtype)
                data[start + offset : start + offset + nbytes] = bad.tobytes()
    tmp = path.with_name(path.name + ".damaged")
    tmp.write_bytes(bytes(data))
    os.replace(tmp, path)


@pytest.mark.parametrize("how", ["truncated", "empty", "header", "indices"])
def test_a_damaged_entry_is_rebuilt(tmp_path, how):
    root = tmp_path / "geometry-cache"
    doc = asset_scene()

    def render():  # a fresh cache object each time: a worker process that starts now
        cache = GeometryCache(root, max_bytes=1 << 30)
        return Renderer(geometry=cache).render(resolved(doc, cache))

    cold = render()
    entries = sorted(root.iterdir())
    assert len(entries) == 2  # the mesh and the shape
    for entry in entries:
        _damage(entry, how)
    again = render()
    assert sources(again) == ["built"]
    assert np.array_equal(again.image, cold.image)
    assert sources(render()) == ["host"]  # rewritten whole


def _fill(root: str, rounds: int) -> None:
    cache = GeometryCache(root, max_bytes=1 << 30)
    arrays, centre, shape = the_shape(np.float32)
    for _ in range(rounds):
        cache.put_shape(ASSET, centre, np.float32, shape)
        cache.put_mesh(arrays)


def test_two_processes_filling_one_entry_are_safe(cache):
    """Two writers replace the same entries over and over; every read is whole or a miss."""
    arrays, centre, shape = the_shape(np.float32)
    ctx = multiprocessing.get_context("spawn")
    writers = [ctx.Process(target=_fill, args=(str(cache.root), 15)) for _ in range(2)]
    for w in writers:
        w.start()
    hits = 0
    while any(w.is_alive() for w in writers):
        reader = GeometryCache(cache.root, max_bytes=1 << 30)  # no memory of earlier reads
        got = reader.shape(ASSET, centre, np.float32)
        if got is not None:
            hits += 1
            assert np.array_equal(got.triangles, shape.triangles)
            assert np.array_equal(got.links, shape.links)
    for w in writers:
        w.join(60)
        assert w.exitcode == 0
    assert GeometryCache(cache.root).shape(ASSET, centre, np.float32) is not None
    mesh = GeometryCache(cache.root).mesh(ASSET)
    assert mesh is not None and np.array_equal(mesh.faces, arrays.faces)
    assert not [p for p in cache.root.iterdir() if p.name.endswith(".tmp")]


def test_device_memory_is_bounded(cache):
    """A budget below one shape keeps nothing uploaded; the host cache still serves."""
    renderer = Renderer(geometry=cache, device_bytes=1 << 20)
    assert isinstance(renderer.shapes, DeviceShapes)
    first = renderer.render(resolved(asset_scene(), cache))
    second = renderer.render(resolved(asset_scene(), cache))
    assert sources(first) == ["built"] and sources(second) == ["host"]
    assert len(renderer.shapes) == 0 and np.array_equal(first.image, second.image)
