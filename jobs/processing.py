"""What a worker does with one claim (:class:`TaskProcessing`, a part of
:class:`jobs.worker.Worker`): resolve the task's scene (the job's, one frame of it),
render it (a whole image or a tile's rows) with the lease kept alive and a live
preview kept up (:mod:`jobs.preview`), estimate its error, store the image and
complete the task; or fail it, defer it on a storage fault, hand it back on
shutdown, or write nothing once the claim is no longer ours.

The attributes it uses are the worker's: ``store``, ``images``, ``assets``,
``geometry``, ``limits``, ``lease_seconds``, ``heartbeat_seconds``,
``preview_seconds``, ``tile_rows``, ``error_estimate``, ``worker_id``, ``_storage``,
``_last_beat``, and its methods ``_interrupt_now`` and ``_reset_renderer``.
"""

from __future__ import annotations

import logging
import time

from sqlalchemy.exc import SQLAlchemyError

from jobs.assemble import assemble_frame
from jobs.heartbeat import LeaseKeeper
from jobs.images import NotOwned
from jobs.models import Claim
from jobs.preview import LivePreview
from jobs.storage import image_dirs, is_storage_error
from kernels.animation import scene_for_frame
from kernels.error_budget import check_error
from kernels.geocache import resolve_with_cache
from kernels.meshio import MeshFileLimits
from kernels.meshresolve import resolve_meshes
from kernels.render import RenderCancelled, Renderer, RenderError
from kernels.scene import SceneError, parse_scene

__all__ = ["TaskProcessing"]

log = logging.getLogger("brass.worker")


class TaskProcessing:
    """The claim-processing half of :class:`jobs.worker.Worker` (see the module)."""

    def _process(self, claim: Claim, renderer: Renderer) -> None:
        """Render the claim's task (the job's one image, a frame or a tile) and store
        it; an assembly task stacks the frame's tiles instead."""
        job, attempt, task = claim.job, claim.attempt, claim.task
        log.info("worker %s: job %s attempt %d %s", self.worker_id, job.id, attempt, task)
        if task is not None and task.kind == "assemble":
            self._assemble(claim)
            return
        try:
            scene = self._task_scene(job.scene, task)
        except SceneError as exc:
            self._fail(claim, f"invalid scene: {exc}")
            return
        except OSError as exc:  # the asset cannot be read here: this host's fault
            self._storage_fault(claim, f"cannot read the scene's assets: {exc}")
            return
        rows = None if task is None else task.rows
        keeper = self._keeper(claim)
        live = LivePreview(scene.camera.width, scene.camera.height, rows,
                           delay=self.preview_seconds, always=rows is not None)  # fmt: skip
        with keeper:
            result = self._render(claim, renderer, scene, keeper, live)
            if result is None:
                return
            if keeper.lost.is_set():  # lost during the last tile: write nothing
                log.info("worker %s: job %s finished but no longer ours", self.worker_id, job.id)
                return
            stored = self._store_result(claim, result, preview=live.final(result.image))
        if stored and rows is not None:
            self._assemble_if_last(claim)

    def _render(self, claim: Claim, renderer: Renderer, scene, keeper: LeaseKeeper, live):
        """Render the claim's task, its progress and live preview going to the lease
        thread, and estimate its error; the result, or None once the task was
        handed back (a stop), lost (cancelled, taken up again) or failed."""
        job, attempt = claim.job, claim.attempt
        rows = None if claim.task is None else claim.task.rows
        why: list[str] = []

        def progress(fraction: float) -> None:
            keeper.preview = live.blob
            keeper.progress = fraction

        def cancelled() -> bool:
            # The thread notices a lost job during a long tile; the read here makes
            # a cancel land within one tile however short the tiles are.
            if self._interrupt_now():
                why.append("stop")
            elif keeper.lost.is_set() or not self._owns(job.id, attempt):
                why.append("lost")
            return bool(why)

        options = {"progress": progress, "cancelled": cancelled, "tile_rows": self.tile_rows}
        try:
            if rows is not None:  # a band of a tiled job is not estimated (docs/service.md)
                return renderer.render(scene, rows=rows, on_rows=live.on_rows, **options)
            result = renderer.render(scene, on_rows=live.on_rows, **options)
            return check_error(renderer, scene, result, self.error_estimate,
                               lambda s: renderer.render(s, **options))  # fmt: skip
        except RenderCancelled:
            if why == ["stop"] and self.store.release(job.id, attempt):
                log.info("worker %s: job %s handed back to the queue", self.worker_id, job.id)
            elif why != ["stop"]:
                log.info("worker %s: job %s cancelled or taken up again", self.worker_id, job.id)
        except RenderError as exc:
            self._reset_renderer()
            self._fail(claim, str(exc))
        except Exception as exc:  # any render failure fails the job only
            log.exception("worker %s: job %s: render failed", self.worker_id, job.id)
            self._reset_renderer()
            self._fail(claim, f"render failed: {type(exc).__name__}: {exc}")
        return None

    def _task_scene(self, document: dict, task):
        """The scene the task renders: the job's, resolved; of a frame, that frame's."""
        scene = self._resolve(parse_scene(document, self.limits))
        if task is not None and task.frame is not None:
            scene = scene_for_frame(scene, task.frame, limits=self.limits)
        return scene

    def _keeper(self, claim: Claim) -> LeaseKeeper:
        return LeaseKeeper(
            self.store,
            claim.job.id,
            claim.attempt,
            lease_seconds=self.lease_seconds,
            check_seconds=min(self.heartbeat_seconds, self.lease_seconds / 3),
            on_write=self._heard,
            preview_seconds=self.preview_seconds,
        )

    def _assemble_if_last(self, tile: Claim) -> None:
        """After a tile: if it was the frame's last, take the frame's assembly."""
        claim = self.store.leases.claim_assembly(
            tile.job.id, tile.task.frame, self.worker_id, self.lease_seconds
        )
        if claim is not None:
            self._last_beat = time.monotonic()
            self._assemble(claim)

    def _assemble(self, claim: Claim) -> None:
        assemble_frame(self, claim)

    def _resolve(self, scene):
        """The scene with its asset meshes read from the asset store (this host's copy,
        fetched from the database first if need be). Without a store (a worker made
        without one) an asset mesh fails the job, naming the object."""
        if all(getattr(o, "resolved", True) for o in scene.objects):
            return scene
        source = self.assets.bytes if self.assets is not None else None
        # The upload checked the asset's size against max_asset_bytes already.
        unlimited = MeshFileLimits(max_bytes=1 << 62)
        return resolve_with_cache(scene, self.geometry, lambda s: resolve_meshes(
            s, assets=source, limits=self.limits, file_limits=unlimited))  # fmt: skip

    def _owns(self, job_id: str, attempt: int) -> bool:
        try:
            return self.store.owns(job_id, attempt)
        except SQLAlchemyError as exc:  # unreachable for now: the lease decides
            log.warning("worker %s: ownership check of %s failed: %s", self.worker_id, job_id, exc)
            return True

    def _heard(self, monotonic_time: float) -> None:
        """A heartbeat refreshed our registry row (called from the lease thread)."""
        self._last_beat = monotonic_time

    def _store_result(self, claim: Claim, result, *, preview: bytes | None = None) -> bool:
        """Store the image (the master and, but for a tile, the job's format, durable)
        and then complete the task (with its whole live ``preview``, if any); a storage
        fault defers it instead. ``store_seconds`` joins the stats. True once
        completed."""
        job, attempt = claim.job, claim.attempt
        metadata = {
            **(claim.task.metadata() if claim.task is not None else {}),
            "Software": "brass",
            "brass:job_id": job.id,
            "brass:attempt": attempt,
            "brass:request_sha256": job.body_sha256,
            "brass:device": str(result.stats.get("device", "")),
            "brass:kernel": str(result.stats.get("kernel", "")),
        }
        t0 = time.perf_counter()
        try:
            tile = claim.task is not None and claim.task.rows is not None
            formats = () if tile else (job.output_format,)  # a tile is only read as EXR
            key = self.images.put(job.id, attempt, result.image, metadata, formats=formats)
        except NotOwned:
            log.info("worker %s: job %s finished but no longer ours", self.worker_id, job.id)
            return False
        except SQLAlchemyError:
            raise  # the database is unreachable (after retries): the lease decides
        except Exception as exc:  # a full or read-only disk defers; an OIIO error fails
            problem = is_storage_error(exc, image_dirs(self.images))
            if problem is not None:
                self._storage_fault(claim, problem)
                return False
            log.exception("worker %s: job %s: cannot store the image", self.worker_id, job.id)
            self._fail(claim, f"cannot store the image: {type(exc).__name__}: {exc}")
            return False
        stats = {**result.stats, "store_seconds": time.perf_counter() - t0}
        if self.store.complete(job.id, attempt, stats=stats, image_key=key, preview=preview):
            log.info(
                "worker %s: job %s %s succeeded in %.3f s",
                self.worker_id,
                job.id,
                claim.task,
                result.stats.get("render_seconds", 0.0),
            )
            return True
        self.images.delete(key)  # the job was cancelled or taken up meanwhile
        log.info("worker %s: job %s finished but no longer ours", self.worker_id, job.id)
        return False

    def _fail(self, claim: Claim, error: str) -> None:
        log.warning("worker %s: job %s failed: %s", self.worker_id, claim.job.id, error)
        self.store.fail(claim.job.id, claim.attempt, error=error)

    # -- storage faults ------------------------------------------------------------

    def _storage_fault(self, claim: Claim, problem: str) -> None:
        """Hand the job back with a back-off and mark this worker unhealthy."""
        delay = self.store.defer(
            claim.job.id,
            claim.attempt,
            error=f"waiting for storage (no attempt used): {problem}",
            base_seconds=self._storage.base_seconds,
            max_seconds=self._storage.max_seconds,
        )
        log.warning(
            "worker %s: job %s handed back for %s s: %s",
            self.worker_id,
            claim.job.id,
            "?" if delay is None else f"{delay:g}",
            problem,
        )
        self._storage.fault(problem)
