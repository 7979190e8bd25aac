"""Prewarm: a starting worker readies the programs its next jobs will likely need.

:func:`start_prewarm` (called once by :meth:`jobs.worker.Worker.run_forever`) shares
program binaries through the job store (:mod:`jobs.binaries`) and starts a daemon
thread that, for each of the ``variants`` kernel variants most used by the last
:data:`RECENT_JOBS` succeeded jobs (or :data:`SEED_SCENES` on a store without any),
gets its program (from the disk, the store, or by building it) and renders the job's
scene once at :data:`TINY` pixels, which runs the work-group function once. Before
that it encodes a tiny image as EXR and PNG, which loads OpenImageIO and its plugins
(about 0.15 s here) before the first job's image needs them.

The thread has an OpenCL context of its own on the worker's device, so the worker's
context stays single-threaded (``Renderer`` is not thread-safe) and a claim never
waits for the whole prewarm: a job that needs the variant being prepared waits for
that one build (:func:`kernels.program.build_program` builds a program once per
process), then loads its binary from the disk; any other job goes ahead at once.

Its state is the worker's registry row's ``prewarm`` (``GET /v1/workers``):
``{"state": "running" | "done" | "failed", "variants": n, "seconds": s}``, ``n`` the
variants ready so far.
"""

from __future__ import annotations

import collections
import logging
import threading
import time

import sqlalchemy as sa

from jobs.binaries import ProgramBinaries
from jobs.schema import jobs as jobs_t
from jobs.schema import workers as workers_t
from kernels.program import use_binary_store
from kernels.scene import Scene, SceneLimits, parse_scene

__all__ = ["RECENT_JOBS", "SEED_SCENES", "TINY", "Prewarm", "pick_scenes", "start_prewarm"]

log = logging.getLogger("brass.prewarm")

RECENT_JOBS = 50
"""How many of the last succeeded jobs' scenes decide which variants are most used."""
TINY = (16, 8)
"""The prewarm render's size (width, height): two work-groups of the fixed local size."""

_SEED = {
    "version": 1,
    "camera": {
        "position": [0, 0, 5],
        "look_at": [0, 0, 0],
        "fov_y": 45,
        "width": TINY[0],
        "height": TINY[1],
    },  # fmt: skip
    "ambient_light": [1, 1, 1],
    "lights": [{"type": "point", "position": [-5, 5, 5]}],
    "objects": [{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "brass"}],
}
SEED_SCENES = (
    _SEED,  # the seed: one brass sphere, no shadows, depth 0
    {**_SEED, "render": {"shadows": True}},
    {
        **_SEED,
        "objects": [
            *_SEED["objects"],
            {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "pewter"},
        ],
        "render": {"shadows": True},
    },
)
"""The variants prewarmed on a store that has no succeeded job yet."""


def _features(scene: Scene):
    from kernels.render import scene_features

    return scene_features(scene)


def _recent_scenes(store, limit: int) -> list[dict]:
    t = jobs_t.c
    stmt = (
        sa.select(t.scene)
        .where(t.status == "succeeded")
        .order_by(t.finished_at.desc())
        .limit(limit)
    )
    return [scene for (scene,) in store.db.all(stmt)]


def pick_scenes(documents, count: int, limits: SceneLimits | None = None) -> list[Scene]:
    """One scene for each of the ``count`` variants most common among ``documents``
    (ties: the one seen first); documents that do not parse or need mesh files (a
    dropped scene, an asset mesh) are skipped."""
    counts: collections.Counter = collections.Counter()
    example: dict = {}
    for doc in documents:
        try:
            scene = parse_scene(doc, limits)
            if not all(getattr(o, "resolved", True) for o in scene.objects):
                continue
            features = _features(scene)
        except Exception:  # a scene the worker would fail too: nothing to prewarm
            continue
        counts[features] += 1
        example.setdefault(features, scene)
    return [example[f] for f, _ in counts.most_common(count)]


def _tiny(scene: Scene) -> Scene:
    width, height = TINY
    return scene.model_copy(
        update={"camera": scene.camera.model_copy(update={"width": width, "height": height})}
    )


def _load_encoders() -> None:
    import numpy as np

    from kernels.image import encode_image

    tiny = np.zeros((TINY[1], TINY[0], 3), np.float32)
    for fmt in ("exr", "png"):
        encode_image(tiny, fmt)


class Prewarm:
    """The prewarm of one worker (see the module docstring); :meth:`run` is the body of
    its thread, :attr:`state` what it reports."""

    def __init__(self, store, worker_id: str, device, variants: int, limits=None):
        self.store = store
        self.worker_id = worker_id
        self.device = device
        self.variants = int(variants)
        self.limits = limits
        self.state = {"state": "running", "variants": 0, "seconds": 0.0}
        self.done = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self, registered) -> None:
        self._thread = threading.Thread(
            target=self.run, args=(registered,), name=f"prewarm-{self.worker_id}", daemon=True
        )
        self._thread.start()

    def close(self, timeout: float = 30.0) -> None:
        """Stop after the variant in hand and wait for it: a process must not exit while
        the thread is inside the OpenCL driver (that aborts it)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def _report(self, **changes) -> None:
        self.state = {**self.state, **changes}
        try:
            with self.store.db.write() as conn:
                conn.execute(
                    workers_t.update()
                    .where(workers_t.c.id == self.worker_id)
                    .values(prewarm=self.state)
                )
        except Exception as exc:  # the report is for people; the prewarm goes on
            log.warning("worker %s: cannot record the prewarm: %s", self.worker_id, exc)

    def run(self, registered=lambda: True) -> None:
        """Prewarm; ``registered()`` says whether the registry row to report in exists
        (waited for up to 30 s)."""
        from kernels.render import Renderer

        t0 = time.perf_counter()
        while not registered() and not self._stop.is_set() and time.perf_counter() - t0 < 30:
            time.sleep(0.02)
        try:
            self._report()
            _load_encoders()
            scenes = pick_scenes(_recent_scenes(self.store, RECENT_JOBS), self.variants,
                                 self.limits)  # fmt: skip
            if not scenes:
                scenes = pick_scenes(SEED_SCENES, self.variants)
            renderer = Renderer(self.device)
            for i, scene in enumerate(scenes, 1):
                if self._stop.is_set():
                    break
                result = renderer.render(_tiny(scene))
                log.info(
                    "worker %s: prewarmed %s (%s)",
                    self.worker_id, result.stats["kernel"], result.stats["program"],
                )  # fmt: skip
                self._report(variants=i, seconds=round(time.perf_counter() - t0, 3))
            state = (
                "failed" if self._stop.is_set() and self.state["variants"] < len(scenes) else "done"
            )
            self._report(state=state, seconds=round(time.perf_counter() - t0, 3))
        except Exception:
            log.exception("worker %s: prewarm failed", self.worker_id)
            self._report(state="failed", seconds=round(time.perf_counter() - t0, 3))
        finally:
            self.done.set()


def start_prewarm(worker, registered) -> Prewarm | None:
    """Share program binaries through ``worker``'s store (unless its
    ``max_program_binary_bytes`` is 0) and start the prewarm thread (unless its
    ``prewarm_variants`` is 0); the thread reports once ``registered()`` is true."""
    if worker.max_program_binary_bytes:
        use_binary_store(ProgramBinaries(worker.store, max_bytes=worker.max_program_binary_bytes))
    if not worker.prewarm_variants:
        return None
    prewarm = Prewarm(
        worker.store, worker.worker_id, worker.renderer.device, worker.prewarm_variants,
        worker.limits,
    )  # fmt: skip
    prewarm.start(registered)
    return prewarm
