"""The asset store contract (:class:`jobs.assets.AssetStore`): both stores pass it,
each with the database it goes with (``open_asset_store``): files on SQLite, the
database on PostgreSQL."""

from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path

import pytest

from jobs import assets as assets_mod
from jobs.assets import (
    AssetStore,
    AssetTooLarge,
    BadAsset,
    DatabaseAssetStore,
    check_scene_assets,
    open_asset_store,
)
from kernels.meshio import read_mesh
from kernels.scene import SceneError, SceneLimits, parse_scene

MESHES = Path(__file__).resolve().parents[2] / "examples" / "meshes"


def chunked(data: bytes, size: int = 1000):
    return (data[i : i + size] for i in range(0, len(data), size))


@pytest.fixture
def asset_store(store, tmp_path):
    assets = open_asset_store(store, tmp_path / "host-a")
    assert isinstance(assets, AssetStore)
    return assets


def leftovers(root: Path) -> list[Path]:
    tmp = root / "tmp"
    return list(tmp.iterdir()) if tmp.exists() else []


@pytest.mark.parametrize("name", ["icosphere.ply", "prism.obj", "knot.glb"])
def test_put_stream_stores_by_hash_and_describes(asset_store, name):
    data = (MESHES / name).read_bytes()
    info = asset_store.put_stream(chunked(data), 1 << 20)
    assert info.id == "sha256:" + hashlib.sha256(data).hexdigest() and info.created
    expected = read_mesh(data).summary()
    assert info.describe() == {"id": info.id, "size": len(data), "format": name[-3:], **expected}
    assert asset_store.exists(info.id) and asset_store.info(info.id) == info
    assert asset_store.bytes(info.id) == data
    assert asset_store.open(info.id).read_bytes() == data
    again = asset_store.put_stream(chunked(data, 7), 1 << 20)
    assert again == info and not again.created  # the same bytes: a no-op


def test_too_large_is_refused_and_nothing_is_kept(asset_store):
    data = (MESHES / "icosphere.ply").read_bytes()
    with pytest.raises(AssetTooLarge, match="max_asset_bytes"):
        asset_store.put_stream(chunked(data), len(data) - 1)
    digest = "sha256:" + hashlib.sha256(data).hexdigest()
    assert not asset_store.exists(digest)
    root = asset_store.cache.root if isinstance(asset_store, DatabaseAssetStore) else None
    assert leftovers(root or asset_store.root) == []


@pytest.mark.parametrize(
    "data, fmt, problem",
    [
        (b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n", None, "PLY"),
        (b"v 0 0 0\nv 1 0 0\nf 1 2 9\n", None, "OBJ"),
        (b"glTF\x02\x00\x00\x00garbage", None, "GLB"),
        (b"v 0 0 0\n", "ply", "PLY"),
        (b"ply\nformat ascii 1.0\n", "glb", "declared glb but its bytes are ply"),
    ],
)
def test_a_file_that_is_not_a_mesh_is_refused_and_not_stored(asset_store, data, fmt, problem):
    with pytest.raises(BadAsset, match=problem):
        asset_store.put_stream([data], 1 << 20, fmt)
    assert not asset_store.exists("sha256:" + hashlib.sha256(data).hexdigest())


def test_unknown_and_malformed_ids(asset_store):
    unknown = "sha256:" + "0" * 64
    assert not asset_store.exists(unknown) and asset_store.info(unknown) is None
    with pytest.raises(FileNotFoundError):
        asset_store.open(unknown)
    for bad in ("sha256:../../etc/passwd", "md5:" + "0" * 32, "sha256:" + "A" * 64):
        with pytest.raises(ValueError, match="not an asset id"):
            asset_store.exists(bad)


def test_another_host_reads_the_asset(store, asset_store, tmp_path):
    """On PostgreSQL a host with an empty data dir fetches the bytes from the
    database (in chunks) and caches them; on SQLite both share the data dir."""
    data = (MESHES / "knot.glb").read_bytes()
    info = asset_store.put_stream(chunked(data), 1 << 20)
    other_dir = tmp_path / ("host-b" if isinstance(asset_store, DatabaseAssetStore) else "host-a")
    other = open_asset_store(store, other_dir)
    assert other.info(info.id) == info
    assert other.bytes(info.id) == data
    if isinstance(other, DatabaseAssetStore):
        assert other.cache.exists(info.id)


@pytest.mark.parametrize(
    "store_url", ["postgresql"], indirect=True
)  # chunks are the database store's
def test_database_chunks(store, tmp_path, monkeypatch):
    monkeypatch.setattr(assets_mod, "CHUNK_BYTES", 1000)
    data = (MESHES / "icosphere.ply").read_bytes()
    assert len(data) > 3000
    info = DatabaseAssetStore(store, tmp_path / "a").put_stream(chunked(data, 4096), 1 << 20)
    reader = DatabaseAssetStore(store, tmp_path / "b")
    assert reader.bytes(info.id) == data
    count = store.db.all(
        assets_mod.sa.select(assets_mod.sa.func.count()).select_from(assets_mod.chunks_t)
    )
    assert count[0][0] == -(-len(data) // 1000)


def _scene(objects):
    return parse_scene(
        {
            "version": 1,
            "camera": {"position": [0, 0, 5], "look_at": [0, 0, 0], "width": 8, "height": 8},
            "lights": [{"type": "point", "position": [0, 5, 5]}],
            "objects": [{**o, "material": "brass"} for o in objects],
        }
    )


def test_check_scene_assets(asset_store):
    data = (MESHES / "icosphere.ply").read_bytes()
    info = asset_store.put_stream([data], 1 << 20)
    missing = "sha256:" + "1" * 64
    sphere = {"type": "sphere", "center": [0, 0, 0], "radius": 1}
    scene = _scene([sphere, {"type": "mesh", "asset": info.id}, {"type": "mesh", "asset": info.id}])
    check_scene_assets(scene, asset_store, SceneLimits())
    limit = SceneLimits(max_primitives=info.triangles)  # + the sphere: one too many
    with pytest.raises(SceneError, match="max_primitives") as exc:
        check_scene_assets(scene, asset_store, limit)
    assert f"{info.triangles + 1} primitives" in str(exc.value)
    with pytest.raises(SceneError, match="max_vertices"):
        check_scene_assets(scene, asset_store, SceneLimits(max_vertices=info.vertices - 1))
    bad = _scene([sphere, {"type": "mesh", "file": "a.ply"}, {"type": "mesh", "asset": missing}])
    with pytest.raises(SceneError) as exc:
        check_scene_assets(bad, asset_store, SceneLimits())
    fields = {e.path: e.message for e in exc.value.errors}
    assert set(fields) == {"objects[1].file", "objects[2].asset"}
    assert "upload" in fields["objects[1].file"] and missing in fields["objects[2].asset"]


def test_uploads_left_by_a_crash_are_swept(store, asset_store, tmp_path):
    root = asset_store.cache.root if isinstance(asset_store, DatabaseAssetStore) else None
    tmp = (root or asset_store.root) / "tmp"
    tmp.mkdir(exist_ok=True)
    old, fresh = tmp / "upload-old", tmp / "upload-fresh"
    old.write_bytes(b"x")
    fresh.write_bytes(b"y")
    os.utime(old, (time.time() - 2 * 86400,) * 2)
    open_asset_store(store, tmp_path / "host-a")
    assert not old.exists() and fresh.exists()


@pytest.mark.parametrize(
    "store_url", ["postgresql"], indirect=True
)  # the cache is the database store's
def test_database_store_reads_uncached_when_the_cache_fails(store, tmp_path, monkeypatch):
    data = (MESHES / "prism.obj").read_bytes()
    info = DatabaseAssetStore(store, tmp_path / "a").put_stream([data], 1 << 20)
    reader = DatabaseAssetStore(store, tmp_path / "b")

    def full_disk(*_):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(reader.cache, "put_file", full_disk)
    assert reader.bytes(info.id) == data and not reader.cache.exists(info.id)
    with pytest.raises(FileNotFoundError):
        reader.bytes("sha256:" + "3" * 64)
