"""Mesh files (PLY, Wavefront OBJ, glTF 2.0 / GLB) read into arrays.

``kernels.meshresolve`` uses this to read a scene's ``file`` and ``asset`` meshes.

The parsing itself is trimesh's (``trimesh.exchange``: numpy-only, and one
library for all three formats).  Around it this module does what a renderer
that reads untrusted files needs:

* sizes are checked before anything large is allocated: the byte size, and
  the element counts a PLY header or a glTF accessor declares;
* a glTF may only carry its data inside itself (the GLB binary chunk or
  ``data:`` URIs): an external URI is refused, so no file name ever comes
  from user input;
* every failure, whatever the library raised, becomes :class:`MeshFileError`
  naming the format and, where known, the line or byte offset;
* the result is checked like an inline mesh (finite coordinates, indices in
  range, non-zero normals) and made triangles-only: polygons are
  fan-triangulated (v0, vi, vi+1), OBJ corners whose normals disagree get
  their own vertex, glTF node transforms are applied.
"""

from __future__ import annotations

import io
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kernels.scene_arrays import first_bad_index

__all__ = [
    "FORMATS",
    "MeshData",
    "MeshFileError",
    "MeshFileLimits",
    "read_mesh",
    "sniff_format",
]

FORMATS = ("ply", "obj", "gltf", "glb")


class MeshFileError(ValueError):
    """A mesh file that cannot be read; the message names the format and where."""

    def __init__(self, fmt: str, message: str):
        self.format = fmt
        super().__init__(f"{fmt.upper() if fmt != 'gltf' else 'glTF'}: {message}")


@dataclass(frozen=True)
class MeshFileLimits:
    """Sizes one mesh file may reach (checked before the big allocations)."""

    max_bytes: int = 256 << 20
    max_vertices: int = 20_000_000
    max_faces: int = 20_000_000


@dataclass(frozen=True, eq=False)
class MeshData:
    """A triangle mesh read from a file: float64 (n, 3), int64 (m, 3), normals or None."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None

    def summary(self) -> dict:
        """What api.md's asset description reports: counts, bounds, whether normals exist."""
        lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
        return {
            "triangles": len(self.faces),
            "vertices": len(self.vertices),
            "bounds": [lo.tolist(), hi.tolist()],
            "normals": self.normals is not None,
        }


def sniff_format(data: bytes, name: str | None = None) -> str:
    """The format of ``data``: from ``name``'s extension, else from the first bytes."""
    if name:
        ext = os.path.splitext(name)[1].lower().lstrip(".")
        if ext in FORMATS:
            return ext
    if data[:4] == b"glTF":
        return "glb"
    if data[:3] == b"ply":
        return "ply"
    if data.lstrip()[:1] == b"{":
        return "gltf"
    return "obj"


def read_mesh(
    source: bytes | str | os.PathLike,
    format: str | None = None,
    *,
    limits: MeshFileLimits | None = None,
) -> MeshData:
    """Read a mesh file (bytes, or a path) into triangle arrays; raises MeshFileError."""
    limits = limits or MeshFileLimits()
    name = None
    if not isinstance(source, (bytes, bytearray, memoryview)):
        name = os.fspath(source)
        size = os.path.getsize(name)
        if size > limits.max_bytes:
            raise MeshFileError(
                sniff_format(b"", name) if format is None else format,
                f"{size} bytes exceed the limit of {limits.max_bytes} bytes",
            )
        source = Path(name).read_bytes()
    data = bytes(source)
    fmt = (format or sniff_format(data, name)).lower().lstrip(".")
    if fmt not in FORMATS:
        raise MeshFileError(fmt, f"unknown mesh format: use one of {', '.join(FORMATS)}")
    if len(data) > limits.max_bytes:
        raise MeshFileError(fmt, f"{len(data)} bytes exceed the limit of {limits.max_bytes} bytes")
    if not data:
        raise MeshFileError(fmt, "the file is empty")
    reader = {"ply": _read_ply, "obj": _read_obj, "gltf": _read_gltf, "glb": _read_gltf}[fmt]
    try:
        return _checked(fmt, *reader(data, fmt, limits), limits)
    except MeshFileError:
        raise
    except (MemoryError, RecursionError) as exc:
        raise MeshFileError(
            fmt, f"too large or too deeply nested to read ({type(exc).__name__})"
        ) from None
    except Exception as exc:  # the libraries raise anything on corrupt input
        raise MeshFileError(fmt, f"corrupt or unsupported file: {_reason(exc)}") from None


def _reason(exc: Exception) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    text = text[:200]
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


# ---------------------------------------------------------------------------
# PLY


_PLY_END = re.compile(rb"end_header[ \t]*\r?\n")
_PLY_SIZES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
    "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}  # fmt: skip


def _ply_header(data: bytes, limits: MeshFileLimits) -> None:
    """Check the declared element counts against the limits and the file's size."""
    if not re.match(rb"ply\r?\n", data):
        raise MeshFileError("ply", "byte 0: the file does not start with 'ply'")
    end = _PLY_END.search(data, 0, 1 << 16)
    if end is None:
        raise MeshFileError("ply", "no 'end_header' line within the first 65536 bytes")
    lines = data[: end.start()].decode("ascii", "replace").splitlines()
    body = len(data) - end.end()
    binary = False
    counts: list[tuple[str, int, int]] = []  # element, count, minimum bytes per row
    for number, line in enumerate(lines, 1):
        words = line.split()
        if words[:1] == ["format"]:
            binary = len(words) > 1 and words[1].startswith("binary")
        elif words[:1] == ["element"]:
            if len(words) != 3 or not words[2].isdigit():
                raise MeshFileError("ply", f"line {number}: element needs a name and a count")
            counts.append((words[1], int(words[2]), 0))
        elif words[:1] == ["property"] and counts:
            el, n, row = counts[-1]
            # A list property costs at least its count's bytes; a scalar its size.
            size = (
                _PLY_SIZES.get(words[2] if words[1] == "list" else words[1], 1)
                if len(words) > 2
                else 1
            )
            counts[-1] = (el, n, row + size)
    for el, n, row in counts:
        limit = {"vertex": limits.max_vertices, "face": limits.max_faces}.get(el)
        if limit is not None and n > limit:
            raise MeshFileError(
                "ply", f"header declares {n} {el} elements, over the limit of {limit}"
            )
        # Each row takes at least 1 byte of text, or its fixed size in binary.
        need = n * (max(row, 1) if binary else 2)
        if need > body:
            raise MeshFileError(
                "ply",
                f"truncated: the header declares {n} {el} elements (at least {need} bytes) but "
                f"only {body} bytes follow the header at byte {end.end()}",
            )


def _read_ply(data: bytes, fmt: str, limits: MeshFileLimits):
    from trimesh.exchange.ply import load_ply

    _ply_header(data, limits)
    kw = load_ply(io.BytesIO(data), skip_materials=True)
    faces = kw.get("faces")
    if faces is None or len(faces) == 0:
        raise MeshFileError("ply", "no faces: a mesh needs an element 'face' with vertex_indices")
    return kw["vertices"], _fan(np.asarray(faces)), kw.get("vertex_normals")


def _fan(faces: np.ndarray) -> np.ndarray:
    """(m, k) polygons, k >= 3, as (m·(k-2), 3) triangles (v0, vi, vi+1), face by face."""
    if faces.ndim != 2 or faces.shape[1] < 3:
        raise ValueError(f"faces have shape {faces.shape}: each needs at least 3 indices")
    k = faces.shape[1]
    if k == 3:
        return faces
    i = np.arange(1, k - 1)
    tris = np.stack([np.repeat(faces[:, :1], k - 2, axis=1), faces[:, i], faces[:, i + 1]], axis=2)
    return tris.reshape(-1, 3)


# ---------------------------------------------------------------------------
# OBJ


def _read_obj(data: bytes, fmt: str, limits: MeshFileLimits):
    from trimesh.exchange.obj import load_obj

    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        raise MeshFileError("obj", f"line {line} (byte {exc.start}): not UTF-8 text") from None
    if "\0" in text:
        line = text.count("\n", 0, text.index("\0")) + 1
        raise MeshFileError("obj", f"line {line}: a NUL byte; this is not an OBJ text file")
    n_v = len(re.findall(r"^[ \t]*v[ \t]", text, re.M))
    n_f = len(re.findall(r"^[ \t]*f[ \t]", text, re.M))
    if n_v > limits.max_vertices:
        raise MeshFileError("obj", f"{n_v} vertices exceed the limit of {limits.max_vertices}")
    if n_f > limits.max_faces:
        raise MeshFileError("obj", f"{n_f} faces exceed the limit of {limits.max_faces}")
    if n_f == 0:
        raise MeshFileError("obj", "no faces ('f' lines): a mesh needs at least one")
    if re.search(r"^[ \t]*f[ \t][^\n]*(?<![\w.])-\d", text, re.M):
        text = _absolute_indices(text)
    # maintain_order=False lets trimesh give a corner whose normal differs from
    # another corner's at the same position its own vertex (per-corner normals).
    kw = load_obj(
        io.StringIO(text), skip_materials=True, group_material=False, maintain_order=False
    )
    parts = [(g, np.eye(4)) for g in kw.get("geometry", {"": kw}).values()]
    return _concat(parts)


def _absolute_indices(text: str) -> str:
    """OBJ's relative indices (-1: the latest vertex so far) made absolute.

    trimesh counts a negative index from the end of the whole file, which is
    wrong once faces and vertices interleave. Rare in practice, so this is a
    plain loop over lines, taken only when some face has a negative index.
    """
    counts = {"v": 0, "vt": 0, "vn": 0}
    out = []
    for line in text.splitlines():
        words = line.split()
        if words and words[0] in counts:
            counts[words[0]] += 1
        elif words and words[0] == "f":
            corners = []
            for corner in words[1:]:
                parts = corner.split("/")
                for i, key in enumerate(("v", "vt", "vn")[: len(parts)]):
                    if parts[i].startswith("-"):
                        parts[i] = str(counts[key] + int(parts[i]) + 1)
                corners.append("/".join(parts))
            line = "f " + " ".join(corners)
        out.append(line)
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------------------
# glTF 2.0 / GLB


def _gltf_json(data: bytes, fmt: str) -> dict:
    """The glTF JSON document, after the GLB container's header checks."""
    if fmt == "glb":
        if len(data) < 20 or data[:4] != b"glTF":
            raise MeshFileError("glb", "byte 0: no 'glTF' magic and 20-byte header")
        version, length = np.frombuffer(data, "<u4", 2, 4)
        if version != 2:
            raise MeshFileError("glb", f"byte 4: version {version}, only glTF 2.0 is read")
        if length != len(data):
            raise MeshFileError(
                "glb", f"byte 8: header says {length} bytes, the file has {len(data)}"
            )
        chunk_len, chunk_type = np.frombuffer(data, "<u4", 2, 12)
        if chunk_type != 0x4E4F534A or 20 + int(chunk_len) > len(data):
            raise MeshFileError("glb", "byte 12: the first chunk is not a complete JSON chunk")
        raw = data[20 : 20 + int(chunk_len)]
    else:
        raw = data
    try:
        doc = json.loads(raw)
    except (ValueError, RecursionError) as exc:
        raise MeshFileError(fmt, f"the JSON does not parse: {_reason(exc)}") from None
    if not isinstance(doc, dict):
        raise MeshFileError(fmt, "the JSON is not an object")
    return doc


_GLTF_COMPONENT = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_GLTF_TYPE = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


def _check_gltf_doc(doc: dict, fmt: str, limits: MeshFileLimits, size_limit: int) -> None:
    for kind in ("buffers", "images"):
        for i, item in enumerate(doc.get(kind) or []):
            uri = item.get("uri") if isinstance(item, dict) else None
            if uri is not None and not (isinstance(uri, str) and uri.startswith("data:")):
                raise MeshFileError(
                    fmt,
                    f"{kind}[{i}].uri names an external file ({str(uri)[:60]!r}): only data "
                    "inside the file is read (a GLB binary chunk or data: URIs)",
                )
    cap = 3 * max(limits.max_vertices, limits.max_faces)
    for i, acc in enumerate(doc.get("accessors") or []):
        count = acc.get("count") if isinstance(acc, dict) else None
        if not isinstance(count, int) or not 0 <= count <= cap:
            raise MeshFileError(fmt, f"accessors[{i}].count is {count!r}: over the limit of {cap}")
        # An accessor's array is at most as big as the file (its data lives in
        # it); one without a bufferView would be zeros of any size: refuse that.
        size = _GLTF_COMPONENT.get(acc.get("componentType"), 4) * _GLTF_TYPE.get(
            acc.get("type"), 16
        )
        if count * size > size_limit:
            raise MeshFileError(
                fmt, f"accessors[{i}] needs {count * size} bytes, more than the file's {size_limit}"
            )


def _read_gltf(data: bytes, fmt: str, limits: MeshFileLimits):
    from trimesh.exchange.gltf import load_glb, load_gltf
    from trimesh.scene.transforms import SceneGraph

    doc = _gltf_json(data, fmt)
    _check_gltf_doc(doc, fmt, limits, len(data))
    if fmt == "glb":
        kw = load_glb(io.BytesIO(data), skip_materials=True, merge_primitives=False)
    else:
        kw = load_gltf(io.BytesIO(data), resolver=None, skip_materials=True)
    graph = SceneGraph(base_frame=kw.get("base_frame", "world"))
    edges = [
        (
            e["frame_from"],
            e["frame_to"],
            {k: v for k, v in e.items() if k not in ("frame_from", "frame_to")},
        )
        for e in kw.get("graph", [])
    ]
    graph.from_edgelist(edges, strict=True)
    parts = []
    for node in graph.nodes_geometry:
        matrix, name = graph[node]
        geom = kw["geometry"].get(name)
        if geom is not None and geom.get("faces") is not None:  # skip points and lines
            parts.append((geom, np.asarray(matrix, np.float64)))
    if not parts:
        raise MeshFileError(fmt, "no triangle primitive in any mesh of the scene")
    return _concat(parts)


def _concat(parts: list[tuple[dict, np.ndarray]]):
    """One mesh of many parts, each moved by its 4 × 4 node matrix."""
    vs, fs, ns, offset = [], [], [], 0
    with_normals = all(g.get("vertex_normals") is not None for g, _ in parts)
    for geom, matrix in parts:
        v = np.asarray(geom["vertices"], np.float64).reshape(-1, 3)
        f = _fan(np.asarray(geom["faces"]))
        m, t = matrix[:3, :3], matrix[:3, 3]
        vs.append(v @ m.T + t)
        fs.append(f.astype(np.int64) + offset)
        if with_normals:
            n = np.asarray(geom["vertex_normals"], np.float64).reshape(-1, 3)
            ns.append(n @ np.linalg.inv(m) if not np.allclose(m, np.eye(3)) else n)
        offset += len(v)
    if not fs:
        raise ValueError("no faces")
    normals = np.concatenate(ns) if with_normals else None
    return np.concatenate(vs), np.concatenate(fs), normals


# ---------------------------------------------------------------------------
# Checks shared by every format


def _checked(fmt, vertices, faces, normals, limits: MeshFileLimits) -> MeshData:
    vertices = np.ascontiguousarray(vertices, np.float64).reshape(-1, 3)
    faces = np.ascontiguousarray(faces, np.int64).reshape(-1, 3)
    n, m = len(vertices), len(faces)
    if n > limits.max_vertices:
        raise MeshFileError(fmt, f"{n} vertices exceed the limit of {limits.max_vertices}")
    if m > limits.max_faces:
        raise MeshFileError(fmt, f"{m} triangles exceed the limit of {limits.max_faces}")
    if m == 0:
        raise MeshFileError(fmt, "the file has no triangles")
    if not np.isfinite(vertices).all():
        i = int(np.argmax(~np.isfinite(vertices).all(axis=1)))
        raise MeshFileError(fmt, f"vertex {i} has a non-finite coordinate")
    bad = first_bad_index(faces, n)
    if bad is not None:
        raise MeshFileError(
            fmt, f"face {bad[0]} names vertex {faces[bad]}, out of range (0 ≤ index < {n})"
        )
    if normals is not None:
        normals = np.ascontiguousarray(normals, np.float64).reshape(-1, 3)
        usable = len(normals) == n and np.isfinite(normals).all()
        # A file's zero normal (an exporter's placeholder) is not an error: the
        # mesh is read flat, as a file without normals.
        if not usable or not np.any(normals != 0.0, axis=1).all():
            normals = None
    return MeshData(vertices, faces, normals)
