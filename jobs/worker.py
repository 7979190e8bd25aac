"""Render workers: claim a job, render it in tiles on OpenCL, store the image.

A worker is one process with one OpenCL context (:class:`kernels.render.Renderer`).
It holds a lease on the job it renders, kept alive by a thread
(:class:`jobs.heartbeat.LeaseKeeper`) that runs while a tile is in flight, however
long the tile takes; the thread also notices at once when the job was cancelled or
taken up again, and the render stops at the next tile (automatic tiles take about
:data:`kernels.render.TILE_SECONDS`) without writing anything. Every write carries
the claim's attempt number (see :mod:`jobs.store`).

Shutdown (SIGTERM or SIGINT, or the ``stop`` event): no new job is claimed; the
running one may finish within ``shutdown_grace`` seconds, else it is stopped at the
next tile and released back to the queue (no attempt burnt). A second signal
releases at the next tile at once. Either way the job is finished or handed back,
never lost; a worker killed outright loses only its lease, and the job is taken up
again when the lease runs out.

A render that fails (scene refused, kernel build error, device error, out of
memory) fails its job with the reason; the worker opens a fresh OpenCL context and
goes on with the next job. An image that cannot be stored because the disk is
read-only, full or gone is the host's fault, not the job's (:mod:`jobs.storage`):
the job is handed back with a back-off (:meth:`jobs.store.JobStore.defer`, no attempt
burnt), the worker records the problem in its registry row (``GET /v1/workers``
shows it unhealthy) and claims nothing until its storage passes a probe again.

Registry and waiting: :meth:`Worker.run_forever` registers the worker in the store's
``workers`` table (host, pid, device) and keeps it fresh (claims and job heartbeats
do so; an idle worker calls ``worker_heartbeat`` every third of its lease). An idle
worker waits to be woken by a submit, release or reap (PostgreSQL: LISTEN/NOTIFY; a
SQLite file: a wake-up socket, :class:`jobs.backends.SocketListener`) and looks again
every ``idle_poll_seconds`` anyway, for leases that ran out; where nothing wakes it
(an in-memory SQLite) it polls every ``poll_seconds``.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import time
import uuid

from jobs.assets import AssetStore, open_asset_store
from jobs.housekeeping import sweep_images
from jobs.images import ImageStore
from jobs.prewarm import start_prewarm
from jobs.processing import TaskProcessing
from jobs.routing import device_tags, parse_tags
from jobs.startup import open_images, open_store
from jobs.storage import image_dirs
from jobs.storage_health import StorageHealth
from jobs.store import JobStore
from kernels.error_estimate import DEFAULT_ESTIMATE, EstimateSettings
from kernels.geocache import (
    DEFAULT_DEVICE_BYTES,
    DEFAULT_HOST_BYTES,
    GeometryCache,
)
from kernels.render import Renderer
from kernels.scene import SceneLimits

__all__ = ["Worker", "run_worker_process", "sweep_images"]

log = logging.getLogger("brass.worker")


def _or_default(value, default):
    return default if value is None else value


def _default_worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"


class Worker(TaskProcessing):
    """One render worker (see the module's notes); the options:

    ``heartbeat_seconds``: how often the lease thread looks at the job while it
    renders (default ``min(0.25, lease_seconds / 4)``): a heartbeat write when the
    progress changed or a third of the lease passed, else a cheap ownership read.
    ``preview_seconds``: a render running this long starts a live preview, written
    with a heartbeat at most this often (:mod:`jobs.preview`; a tile's at once).
    ``storage_backoff_seconds``: after a storage fault the job waits this long,
    doubling with each fault up to ``max_storage_backoff_seconds``; the worker probes
    its storage as often (:class:`jobs.storage_health.StorageHealth`).
    ``image_ttl_seconds``: when set, the idle worker runs the housekeeping pass
    (:func:`jobs.housekeeping.sweep_images`: expired images, orphans, old jobs) every
    ``sweep_seconds``. ``renderer``: use this one instead of opening ``device``.
    ``idle_poll_seconds``: on a store that notifies (PostgreSQL), how often an idle
    worker looks for work it was not told about (default ``max(2, poll_seconds)``).
    ``prewarm_variants``, ``max_program_binary_bytes``: :mod:`jobs.prewarm`.
    ``geometry_dir``: this host's prepared-geometry cache (``kernels.geocache``; None:
    none), bounded by ``geometry_cache_bytes``; ``device_geometry_bytes`` bounds the
    shapes the worker's renderer keeps uploaded for repeat jobs.
    ``tags``: it claims only jobs that require no tag beyond these and its device's
    (:mod:`jobs.routing`).
    ``error_estimate``: how an fp32 job's error is sampled (``kernels.error_budget``);
    None: only jobs with an error budget are estimated.
    """

    def __init__(
        self,
        store: JobStore,
        images: ImageStore,
        *,
        worker_id: str | None = None,
        device: str | None = None,
        lease_seconds: float = 30,
        poll_seconds: float = 0.5,
        tile_rows: int | None = None,
        limits: SceneLimits | None = None,
        heartbeat_seconds: float | None = None,
        preview_seconds: float = 1.0,
        shutdown_grace: float = 10.0,
        image_ttl_seconds: float | None = None,
        sweep_seconds: float = 60.0,
        renderer: Renderer | None = None,
        idle_poll_seconds: float | None = None,
        storage_backoff_seconds: float = 1.0,
        max_storage_backoff_seconds: float = 300.0,
        assets: AssetStore | None = None,
        prewarm_variants: int = 0,
        max_program_binary_bytes: int = 0,
        geometry_dir: str | os.PathLike | None = None,
        geometry_cache_bytes: int = DEFAULT_HOST_BYTES,
        device_geometry_bytes: int = DEFAULT_DEVICE_BYTES,
        tags: tuple[str, ...] | str = (),
        error_estimate: EstimateSettings | None = DEFAULT_ESTIMATE,  # None: off
    ):
        if lease_seconds <= 0:
            raise ValueError("lease_seconds must be > 0")
        self.store = store
        self.images = images
        # Latency (jobs.prewarm): variants readied at start; 0 bytes: no shared binaries.
        self.prewarm_variants = prewarm_variants
        self.max_program_binary_bytes = max_program_binary_bytes
        self.prewarm = None
        self.assets = assets
        self.worker_id = worker_id or _default_worker_id()
        self.tags = parse_tags(tags)  # farm controls: plus its device's, once opened
        self.device = device
        self.lease_seconds = float(lease_seconds)
        self.poll_seconds = float(poll_seconds)
        self.tile_rows = tile_rows
        self.limits = limits
        self.heartbeat_seconds = _or_default(heartbeat_seconds, min(0.25, self.lease_seconds / 4))
        self.preview_seconds = float(preview_seconds)  # jobs.preview
        self.shutdown_grace = float(shutdown_grace)
        self.image_ttl_seconds = image_ttl_seconds
        self.sweep_seconds = sweep_seconds
        self._storage = self._storage_health(storage_backoff_seconds, max_storage_backoff_seconds)
        self.idle_poll_seconds = _or_default(idle_poll_seconds, max(2.0, self.poll_seconds))
        self._renderer = renderer
        self._own_renderer = renderer is None
        self.geometry = _geometry_cache(geometry_dir, geometry_cache_bytes)
        self.device_geometry_bytes = device_geometry_bytes
        self.error_estimate = error_estimate
        self._init_state()

    def _init_state(self) -> None:
        """The run's state: registration, and stopping as plain attributes (no
        locks: request_stop runs in signal handlers)."""
        self._registered = False
        self._last_beat = 0.0  # monotonic time the registry last heard from us
        self._stop_event = None  # run_forever's ``stop``
        self._stop_requested = False
        self._stop_immediate = False
        self._stop_seen: float | None = None  # monotonic time the stop was first seen
        self._next_sweep = 0.0

    def _storage_health(self, base_seconds: float, max_seconds: float) -> StorageHealth:
        """The image storage's health: while it is full or read-only, probed again
        after ``base_seconds``, doubling up to ``max_seconds``."""
        return StorageHealth(
            lambda: image_dirs(self.images),
            lambda problem: self.store.worker_problem(self.worker_id, problem),
            base_seconds=base_seconds,
            max_seconds=max_seconds,
            name=self.worker_id,
        )

    # -- the renderer ------------------------------------------------------------

    @property
    def renderer(self) -> Renderer:
        """The worker's OpenCL context, opened on first use (RenderError if no device)."""
        if self._renderer is None:
            self._renderer = Renderer(self.device, geometry=self.geometry,
                                      device_bytes=self.device_geometry_bytes)  # fmt: skip
            log.info("worker %s: OpenCL device %s", self.worker_id, self._renderer.device_name)
        return self._renderer

    @property
    def claim_tags(self) -> tuple[str, ...]:
        """The worker's tags and its device's (``fp64``: jobs.routing.device_tags)."""
        return tuple(sorted({*self.tags, *device_tags(getattr(self.renderer, "device", None))}))

    def _reset_renderer(self) -> None:
        """After a failed render: open a fresh context for the next job."""
        if self._own_renderer:
            self._renderer = None

    # -- stopping ----------------------------------------------------------------

    def request_stop(self, *, immediate: bool = False) -> None:
        """Stop claiming; the running job finishes within ``shutdown_grace`` (or, with
        ``immediate``, at the next tile) or is released. Safe in a signal handler."""
        self._stop_immediate = self._stop_immediate or immediate
        self._stop_requested = True

    @property
    def stopping(self) -> bool:
        return self._stop_requested or (self._stop_event is not None and self._stop_event.is_set())

    def _interrupt_now(self) -> bool:
        if not self.stopping:
            return False
        if self._stop_immediate:
            return True
        now = time.monotonic()
        if self._stop_seen is None:
            self._stop_seen = now
        return now - self._stop_seen >= self.shutdown_grace

    # -- one job -------------------------------------------------------------------

    def run_once(self) -> bool:
        """Claim and process one job; False if the queue was empty (or, while the
        worker's storage is faulty, if it still fails its probe)."""
        renderer = self.renderer  # open the device before taking a job
        if not self._storage.ok():
            return False
        claim = self.store.claim(self.worker_id, self.lease_seconds, tags=self.claim_tags)
        if claim is None:
            return False
        self._last_beat = time.monotonic()
        self._process(claim, renderer)
        return True

    @property
    def storage_problem(self) -> str | None:
        """What is wrong with this worker's storage; None while it is writable."""
        return self._storage.problem

    # -- the loop ------------------------------------------------------------------

    def run_forever(self, stop: threading.Event | None = None) -> None:
        """Process jobs until ``stop`` is set or SIGTERM/SIGINT arrives (handlers are
        installed only when called in the main thread). Opens the device first: a
        worker without one raises (``DeviceNotFound``, ``RenderError``) before it
        takes any job. Later errors outside a render are logged and retried with
        backoff."""
        if stop is not None:
            self._stop_event = stop
        restore = self._install_signal_handlers()
        try:
            self.renderer  # noqa: B018 - fail fast without a device
            self.prewarm = start_prewarm(self, lambda: self._registered)
            log.info("worker %s: ready", self.worker_id)
            errors = 0
            while not self.stopping:
                try:
                    self._register_or_beat()
                    worked = self.run_once()
                    errors = 0
                except Exception:
                    # The store is unreachable, the device cannot be reopened, ...:
                    # a job in hand is not lost (its lease runs out); back off, retry.
                    errors += 1
                    log.exception("worker %s: error outside a render", self.worker_id)
                    self._idle(min(30.0, self.poll_seconds * 2**errors))
                    continue
                if not worked:
                    self._maybe_sweep()
                    self._wait_for_work()
        finally:
            restore()
            if self.prewarm is not None:
                self.prewarm.close()
            if self._registered:
                try:
                    self.store.worker_stopped(self.worker_id)
                except Exception:
                    log.exception("worker %s: cannot record the stop", self.worker_id)
            log.info("worker %s: stopped", self.worker_id)

    def _register_or_beat(self) -> None:
        """Register once; then tell the registry we are alive every third of a lease
        (claims and job heartbeats count too)."""
        if not self._registered:
            self.store.register_worker(
                self.worker_id,
                lease_seconds=self.lease_seconds,
                device=self.renderer.device_name,
                tags=self.claim_tags,
            )
            self._registered = True
            self._last_beat = time.monotonic()
        elif time.monotonic() - self._last_beat >= self.lease_seconds / 3:
            self.store.worker_heartbeat(self.worker_id, lease_seconds=self.lease_seconds)
            self._last_beat = time.monotonic()

    def _wait_for_work(self) -> None:
        """Idle: on a store that notifies, until notified (or ``idle_poll_seconds``, or
        a beat is due); else ``poll_seconds``. Wakes within 0.1 s of a stop."""
        if not self.store.notifies:
            self._idle(self.poll_seconds)
            return
        beat_due = self._last_beat + self.lease_seconds / 3
        deadline = min(time.monotonic() + self.idle_poll_seconds, beat_due)
        while not self.stopping and (left := deadline - time.monotonic()) > 0:
            if self.store.wait_for_work(min(left, 0.1)):
                return

    def _idle(self, seconds: float) -> None:
        """Sleep ``seconds``, waking within 0.1 s of a stop (a signal only sets a flag)."""
        deadline = time.monotonic() + seconds
        while not self.stopping and (left := deadline - time.monotonic()) > 0:
            if self._stop_event is not None:
                self._stop_event.wait(min(left, 0.1))
            else:
                time.sleep(min(left, 0.1))

    def _install_signal_handlers(self):
        if threading.current_thread() is not threading.main_thread():
            return lambda: None

        def handler(signum, _frame):
            again = self.stopping
            log.info(
                "worker %s: %s%s", self.worker_id, signal.Signals(signum).name,
                ": releasing the running job" if again else ": finishing up",
            )  # fmt: skip
            self.request_stop(immediate=again)

        previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}

        def restore():
            for s, h in previous.items():
                signal.signal(s, h)

        return restore

    def _maybe_sweep(self) -> None:
        if self.image_ttl_seconds is None or time.monotonic() < self._next_sweep:
            return
        self._next_sweep = time.monotonic() + self.sweep_seconds
        try:
            sweep_images(self.store, self.images, self.image_ttl_seconds)
        except Exception:  # housekeeping must not stop the worker
            log.exception("worker %s: image sweep failed", self.worker_id)


def _geometry_cache(root, max_bytes: int) -> GeometryCache | None:
    """The host's geometry cache, or None (none asked for, or its folder cannot be made)."""
    if root is None or max_bytes <= 0:
        return None
    try:
        return GeometryCache(root, max_bytes)
    except OSError as exc:  # a cache is an optimisation: render without it
        log.warning("geometry cache %s unavailable: %s", root, exc)
        return None


def run_worker_process(database_url: str, data_dir: str, **kw) -> None:
    """The body of a worker process (``brass worker``; ``brass serve --workers N``
    starts it with multiprocessing's spawn). ``kw`` go to :class:`Worker`, except
    ``stop`` (an event, e.g. ``multiprocessing.Event``) which goes to
    :meth:`Worker.run_forever`, and ``cache_puts`` (see
    :class:`jobs.db_images.DatabaseImageStore`)."""
    if not logging.getLogger().handlers:
        logging.basicConfig(
            level=os.environ.get("BRASS_LOG_LEVEL", "INFO"),
            format="%(asctime)s %(levelname)s %(name)s[%(process)d]: %(message)s",
        )
    stop = kw.pop("stop", None)
    cache_puts = kw.pop("cache_puts", True)
    store = open_store(database_url, stop)
    if store is None:
        return
    try:
        images = open_images(store, data_dir, stop, cache_puts=cache_puts)
        if images is not None:
            kw.setdefault("assets", open_asset_store(store, data_dir))
            Worker(store, images, **kw).run_forever(stop)
    finally:
        store.close()
