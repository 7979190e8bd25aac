"""Program binaries shared through the job store (jobs.binaries): the table's
contract on both databases, and real processes with empty PoCL caches loading what
another process built, refusing a corrupted row."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa

from jobs.binaries import ProgramBinaries
from jobs.schema import program_binaries as binaries_t
from jobs.store import JobStore
from kernels.program import ProgramKey

REPO = Path(__file__).resolve().parents[2]


def key(n: int) -> ProgramKey:
    return ProgramKey(device="dev", driver="drv", source_sha256="s" * 64, options=f"-DN={n}")


@pytest.fixture
def binaries(store_url):
    s = JobStore(store_url)
    yield ProgramBinaries(s, max_bytes=1000, max_rows=3)
    s.close()


def test_insert_once_fetch_with_its_hash_and_discard(binaries):
    assert binaries.fetch(key(1).key) is None
    assert binaries.put(key(1), b"first")
    assert not binaries.put(key(1), b"second")  # insert-if-absent: the first stays
    binary, sha = binaries.fetch(key(1).key)
    assert binary == b"first"
    assert sha == "a7937b64b8caa58f03721bb6bacf5c78cb235febe0e70b1b84cd99541461a08e"
    binaries.discard(key(1).key)
    assert binaries.fetch(key(1).key) is None
    assert binaries.put(key(1), b"second")  # stored again after a discard


def test_the_table_is_bounded(binaries):
    assert not binaries.put(key(1), b"x" * 1001)  # over max_bytes: not shared
    assert binaries.fetch(key(1).key) is None
    assert binaries.put(key(2), b"x" * 1000)  # exactly at the bound
    for n in (3, 4, 5):
        assert binaries.put(key(n), b"y")
    assert sorted(binaries.keys()) == sorted(key(n).key for n in (3, 4, 5))  # oldest gone


CHILD = """
import json, sys
import numpy as np
from jobs.binaries import ProgramBinaries
from jobs.store import JobStore
from kernels.program import use_binary_store
from kernels.render import Renderer
from kernels.scene import parse_scene

url, out, doc = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
store = JobStore(url)
use_binary_store(ProgramBinaries(store))
result = Renderer().render(parse_scene(doc))
np.save(out, result.image)
print(json.dumps({"program": result.stats["program"]}))
store.close()
"""

SCENE = {
    "version": 1,
    "camera": {"position": [0, 1, 5], "look_at": [0, 0, 0], "fov_y": 40, "width": 48, "height": 32},
    "ambient_light": [0.2, 0.2, 0.2],
    "lights": [{"type": "point", "position": [-4, 5, 4]}, {"type": "point", "position": [4, 5, 4]}],
    "objects": [{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "brass"}],
    "render": {"max_depth": 3, "shadows": True},
}


def run_child(store_url: str, tmp_path: Path, name: str) -> tuple[str, np.ndarray]:
    """A fresh process whose PoCL cache (and so this host's binaries) is empty."""
    out = tmp_path / f"{name}.npy"
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "POCL_CACHE_DIR": str(tmp_path / name)}
    done = subprocess.run(
        [sys.executable, "-c", CHILD, store_url, str(out), json.dumps(SCENE)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])["program"], np.load(out)


@pytest.mark.slow
def test_one_process_builds_another_loads_it_and_a_corrupted_row_is_rebuilt(store_url, tmp_path):
    origin, built = run_child(store_url, tmp_path, "a")
    assert origin == "built"
    origin, loaded = run_child(store_url, tmp_path, "b")
    assert origin == "store"
    np.testing.assert_array_equal(loaded, built)  # bit for bit

    store = JobStore(store_url)
    try:
        t = binaries_t.c
        ((k, binary, sha),) = store.db.all(sa.select(t.key, t.binary, t.sha256))
        flipped = bytearray(binary)
        flipped[len(flipped) // 2] ^= 0xFF
        with store.db.write() as conn:
            conn.execute(binaries_t.update().where(t.key == k).values(binary=bytes(flipped)))

        origin, rebuilt = run_child(store_url, tmp_path, "c")
        assert origin == "built"  # the hash did not match: refused, compiled
        np.testing.assert_array_equal(rebuilt, built)
        # The bad row was dropped and the new build stored (a build's bytes differ
        # from the last one's: PoCL's binaries are not reproducible).
        ((binary_after, sha_after),) = store.db.all(sa.select(t.binary, t.sha256))
        assert sha_after == hashlib.sha256(binary_after).hexdigest()
        assert bytes(binary_after) != bytes(flipped)
        assert run_child(store_url, tmp_path, "d")[0] == "store"
    finally:
        store.close()


# --- prewarm


def test_pick_scenes_takes_the_most_used_variants_first():
    from jobs.prewarm import SEED_SCENES, pick_scenes

    seed, shadows, floor = SEED_SCENES
    docs = [shadows, floor, floor, {}, {"version": 1}, shadows, floor, seed]
    picked = pick_scenes(docs, 2)
    assert [len(s.objects) for s in picked] == [2, 1]  # floor (3 uses), then shadows (2)
    assert picked[1].render.shadows is True
    assert len(pick_scenes(docs, 10)) == 3  # the bad documents are skipped


def test_a_starting_worker_prewarms_and_reports_it(store_url, images, renderer, tmp_path,
                                                    monkeypatch):  # fmt: skip
    import threading

    from jobs.prewarm import SEED_SCENES
    from jobs.worker import Worker
    from kernels.program import use_binary_store
    from service.schemas import WorkerOut
    from tests.jobs.helpers import submit, wait_for

    monkeypatch.setenv("POCL_CACHE_DIR", str(tmp_path / "pocl"))  # nothing built on this host
    store = JobStore(store_url)
    worker = Worker(store, images, renderer=renderer, worker_id="w-prewarm", poll_seconds=0.05,
                    prewarm_variants=2, max_program_binary_bytes=1 << 24)  # fmt: skip
    stop = threading.Event()
    thread = threading.Thread(target=worker.run_forever, args=(stop,), daemon=True)
    thread.start()
    try:
        done = wait_for(
            lambda: [w for w in store.workers() if w.prewarm and w.prewarm["state"] != "running"],
            timeout=120,
        )
        (done,) = done
        assert done.prewarm["state"] == "done" and done.prewarm["variants"] == 2
        out = WorkerOut.from_record(done).prewarm
        assert out.state == "done" and out.variants == 2 and out.seconds > 0
        assert len(ProgramBinaries(store).keys()) == 2  # shared for the other hosts

        doc = {**SEED_SCENES[0], "camera": {**SEED_SCENES[0]["camera"], "width": 32,
                                            "height": 24}}  # fmt: skip
        job = submit(store, doc)
        finished = wait_for(lambda: (j := store.get(job.id)).status.value == "succeeded" and j,
                            timeout=60)  # fmt: skip
        assert finished.stats["program"] in ("disk", "memory")  # not compiled again
        assert finished.stats["store_seconds"] > 0
    finally:
        stop.set()
        thread.join(60)
        use_binary_store(None)
        store.close()
