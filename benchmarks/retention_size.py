"""What retention frees: a SQLite job store with five big inline meshes, pruned.

Submits and completes ``--jobs`` jobs whose scenes carry an inline mesh of
``--vertices`` vertices (seeded), prints the database's used pages, moves the
store's clock past the scene retention (7 days) and runs one housekeeping pass
(:func:`jobs.housekeeping.sweep_images`), then prints the used pages again. SQLite
keeps the file's size and reuses the freed pages for new rows.

    python benchmarks/retention_size.py
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jobs.housekeeping import SCENE_RETENTION_SECONDS, sweep_images  # noqa: E402
from jobs.images import ImageStore  # noqa: E402
from jobs.store import JobStore  # noqa: E402
from tests.jobs.helpers import sha, tiny_scene  # noqa: E402


class Clock:
    def __init__(self):
        self.t = datetime(2026, 12, 1, tzinfo=UTC)

    def __call__(self) -> datetime:
        return self.t


def used_mib(store: JobStore) -> tuple[float, float]:
    """(MiB in used pages, MiB of the whole file)."""
    with store.engine.connect() as conn:
        pragma = lambda name: conn.exec_driver_sql(f"PRAGMA {name}").scalar()  # noqa: E731
        pages, free, size = pragma("page_count"), pragma("freelist_count"), pragma("page_size")
    return (pages - free) * size / 2**20, pages * size / 2**20


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--jobs", type=int, default=5)
    parser.add_argument("--vertices", type=int, default=200_000)
    args = parser.parse_args()
    rng = np.random.default_rng(1)
    clock = Clock()
    with tempfile.TemporaryDirectory() as tmp:
        store, images = JobStore(f"sqlite:///{tmp}/brass.db", clock=clock), ImageStore(tmp)
        n = args.vertices - args.vertices % 3
        for _ in range(args.jobs):
            scene = tiny_scene()
            mesh = {"type": "mesh", "material": "brass",
                    "vertices": rng.uniform(-1, 1, (n, 3)).round(6).tolist(),
                    "faces": [[i, i + 1, i + 2] for i in range(0, n, 3)]}  # fmt: skip
            scene["objects"].append(mesh)
            job, _ = store.submit(scene, output_format="png", body_sha256=sha(scene))
            claim = store.claim("w", 30)
            store.complete(job.id, claim.attempt, stats={}, image_key=f"{job.id}-1")
        used, size = used_mib(store)
        print(f"{args.jobs} jobs done: {used:.1f} MiB used of a {size:.1f} MiB file")
        clock.t += timedelta(seconds=SCENE_RETENTION_SECONDS + 3600)
        t0 = time.perf_counter()
        sweep_images(store, images, SCENE_RETENTION_SECONDS)
        took = time.perf_counter() - t0
        used, size = used_mib(store)
        print(f"one pass 7 days later ({took:.2f} s): {used:.1f} MiB used of a {size:.1f} MiB file")
        store.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
