"""A scene's ``file`` and ``asset`` meshes read into arrays (``resolve_meshes``).

A file resolves against the scene file's folder and must stay inside it; an
asset comes from a callback (the service's asset store).  Each distinct file
or asset is read once, however many meshes name it, and its shape key is the
``sha256:`` of its bytes, the same as its asset id would be.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path

from kernels.meshio import MeshData, MeshFileError, MeshFileLimits, read_mesh, sniff_format
from kernels.scene import FieldError, Mesh, Scene, SceneError, SceneLimits, check_limits
from kernels.scene_arrays import MeshArrays

__all__ = ["AssetSource", "mesh_arrays", "resolve_meshes"]


def mesh_arrays(data: MeshData, content: bytes) -> MeshArrays:
    """The shape of a file mesh; its key is the content hash, as an asset id would be."""
    key = "sha256:" + hashlib.sha256(content).hexdigest()
    return MeshArrays.build(data.vertices, data.faces, data.normals, key)


AssetSource = Callable[[str], "bytes | str | os.PathLike"]
"""Asset id (``sha256:…``) → the file's bytes or a local path."""


def resolve_meshes(
    scene: Scene,
    *,
    base_dir: str | os.PathLike | None = None,
    assets: AssetSource | None = None,
    limits: SceneLimits | None = None,
    file_limits: MeshFileLimits | None = None,
) -> Scene:
    """The scene with every ``file`` and ``asset`` mesh read into arrays.

    ``file`` paths resolve against ``base_dir`` (the scene file's folder) and
    must stay inside it, symbolic links included; ``assets(id)`` gives an
    asset's bytes or path (KeyError or FileNotFoundError when unknown).  One
    file or asset named by many meshes is read once.  Raises SceneError naming
    each bad mesh's field, and checks ``limits`` on the resolved scene.
    """
    file_limits = file_limits or MeshFileLimits()
    cache: dict[str, MeshArrays] = {}
    objects, errors = list(scene.objects), []
    for i, obj in enumerate(objects):
        if not isinstance(obj, Mesh) or obj.resolved:
            continue
        field = "file" if obj.file else "asset"
        try:
            if obj.file:
                arrays = _cached(
                    cache,
                    "file:" + obj.file,
                    lambda o=obj: _file_bytes(o.file, base_dir),
                    obj.file,
                    file_limits,
                )
            else:
                arrays = _cached(
                    cache, obj.asset, lambda o=obj: _asset_bytes(o.asset, assets), None, file_limits
                )
            objects[i] = obj.with_arrays(arrays)
        except (MeshFileError, _SourceError) as exc:
            errors.append(FieldError(f"objects[{i}].{field}", str(exc)))
        except ValueError as exc:  # the transform overflows on the file's vertices
            errors.append(
                FieldError(f"objects[{i}].transform", str(exc).removeprefix("transform: "))
            )
    if errors:
        raise SceneError(errors)
    resolved = scene.model_copy(update={"objects": objects})
    check_limits(resolved, limits or SceneLimits())
    return resolved


class _SourceError(Exception):
    """A file or asset that cannot be fetched (missing, outside the folder, too big)."""


def _cached(cache, name, fetch, file_name, limits: MeshFileLimits) -> MeshArrays:
    if name not in cache:
        content = fetch()
        if not isinstance(content, (bytes, bytearray)):
            content = _read_limited(Path(content), limits)
        if len(content) > limits.max_bytes:
            raise _SourceError(f"{len(content)} bytes exceed the limit of {limits.max_bytes} bytes")
        data = read_mesh(bytes(content), sniff_format(content, file_name), limits=limits)
        cache[name] = mesh_arrays(data, content)
    return cache[name]


def _read_limited(path: Path, limits: MeshFileLimits) -> bytes:
    size = path.stat().st_size
    if size > limits.max_bytes:
        raise _SourceError(f"{size} bytes exceed the limit of {limits.max_bytes} bytes")
    return path.read_bytes()


def _file_bytes(name: str, base_dir) -> bytes | Path:
    if base_dir is None:
        raise _SourceError(
            "a mesh file is read only by `brass render` beside the scene file; for the "
            "service, upload the file (POST /v1/assets) and name it by its asset id"
        )
    root = Path(base_dir).resolve()
    path = (root / name).resolve()
    if not path.is_relative_to(root):
        raise _SourceError(f"{name!r} leads outside the scene's folder (through a link)")
    if not path.is_file():
        raise _SourceError(f"no file {name!r} in the scene's folder {str(root)!r}")
    return path


def _asset_bytes(asset: str, assets: AssetSource | None):
    if assets is None:
        raise _SourceError("assets are not available here: render the scene through the service")
    try:
        return assets(asset)
    except (KeyError, FileNotFoundError):
        raise _SourceError(
            f"unknown asset {asset}: upload the file first (POST /v1/assets)"
        ) from None
