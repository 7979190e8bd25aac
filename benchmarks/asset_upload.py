"""Upload a large mesh to a real ``brass serve``: how long ``POST /v1/assets`` takes.

Writes a binary PLY grid of ``--side``² vertices (two triangles a cell), starts
``brass serve --workers 0`` on a temporary data directory (SQLite, or
``--database URL``), uploads the file once with :meth:`brass.Client.upload`, then
again (the client's ``HEAD`` by hash finds it: nothing is sent), and prints the
times and the server's peak memory (its ``VmHWM``).

    python benchmarks/asset_upload.py --side 1000     # 36 MiB, 2 M faces
    python benchmarks/asset_upload.py --side 2500     # 226 MiB, 12.5 M faces
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.serving import clean_env, serving  # noqa: E402


def grid_ply(path: Path, side: int) -> None:
    ys, xs = np.mgrid[0:side, 0:side].astype(np.float32)
    vertices = np.stack([xs / side, ys / side, np.sin(xs / 7) * 0.1], -1).reshape(-1, 3)
    cell = (np.arange(side - 1)[:, None] * side + np.arange(side - 1)[None, :]).ravel()
    faces = np.concatenate(
        [
            np.stack([cell, cell + 1, cell + side], 1),
            np.stack([cell + 1, cell + side + 1, cell + side], 1),
        ]
    )
    rows = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", 3)])
    rows["n"], rows["i"] = 3, faces
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode())
        f.write(vertices.astype("<f4").tobytes())
        f.write(rows.tobytes())


def peak_rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--side", type=int, default=1000)
    parser.add_argument("--database", help="a PostgreSQL URL (default: SQLite in the data dir)")
    args = parser.parse_args()
    from brass.client import Client

    with tempfile.TemporaryDirectory(prefix="brass-asset-bench-") as tmp:
        mesh = Path(tmp) / "grid.ply"
        grid_ply(mesh, args.side)
        print(f"{mesh.stat().st_size / 2**20:.0f} MiB, {args.side**2} vertices")
        with serving(
            Path(tmp) / "data",
            database=args.database,
            env=clean_env(BRASS_BODY_TIMEOUT_SECONDS=600),
            keep_stderr=True,
        ) as server:
            with Client(server.url, "", timeout=600) as client:
                t0 = time.perf_counter()
                asset = client.upload(mesh)
                first = time.perf_counter() - t0
                t0 = time.perf_counter()
                client.upload(mesh)
                again = time.perf_counter() - t0
                info = client._request("GET", f"/v1/assets/{asset}").json()
            print(
                f"stored in {first:.2f} s, found again in {again:.3f} s; {info['triangles']} faces"
            )
            print(f"server peak RSS {peak_rss_mib(server.proc.pid):.0f} MiB")


if __name__ == "__main__":
    main()
