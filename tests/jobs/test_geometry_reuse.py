"""Prepared geometry across jobs: a real Worker on a SQLite file, the real PoCL kernel.

The second job of an asset on one worker takes its shape from device memory
(nothing uploaded but the per-scene arrays); a new worker on the same host
takes it from the host cache without reading the asset's file.  The tests
assert where the geometry came from, not timings (the CPU is shared).
"""

from __future__ import annotations

import numpy as np

from jobs.assets import open_asset_store
from jobs.images import FileImageStore
from jobs.models import JobStatus
from jobs.store import JobStore
from jobs.worker import Worker
from kernels.image import read_image
from tests.jobs.helpers import submit
from tests.kernels.test_geocache import PLY, asset_scene


def sources(job) -> list[str]:
    return [g["source"] for g in job.stats["geometry"]]


def test_a_repeat_job_takes_its_geometry_from_device_memory(tmp_path, monkeypatch):
    data = tmp_path / "data"
    with JobStore(f"sqlite:///{tmp_path / 'brass.db'}") as store:
        images, assets = FileImageStore(data), open_asset_store(store, data)
        asset = assets.put_stream([PLY], 1 << 26).id
        reads = []
        read = assets.bytes
        monkeypatch.setattr(assets, "bytes", lambda key: reads.append(key) or read(key))

        def worker(name: str) -> Worker:
            return Worker(store, images, assets=assets, worker_id=name, poll_seconds=0.05,
                          geometry_dir=data / "geometry-cache")  # fmt: skip

        def run(w: Worker):
            job = submit(store, asset_scene(asset=asset))
            assert w.run_once()
            done = store.get(job.id)
            assert done.status == JobStatus.SUCCEEDED, done.error
            return done

        first_worker = worker("w-1")
        first, repeat = run(first_worker), run(first_worker)
        assert sources(first) == ["built"] and sources(repeat) == ["device"]
        assert reads == [asset]  # the first job read the file; the repeat did not
        assert repeat.stats["geometry"][0]["triangles"] == 20480
        assert repeat.stats["kernel_seconds"] <= repeat.stats["render_seconds"]
        fresh = run(worker("w-2"))  # another process on this host: the host cache
        assert sources(fresh) == ["host"] and reads == [asset]

        def image(job):
            return read_image(images.get_bytes(job.image_key, "exr"))[0]

        assert np.array_equal(image(first), image(repeat))
        assert np.array_equal(image(first), image(fresh))
