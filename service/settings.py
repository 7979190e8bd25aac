"""The service's settings: one class, read from ``BRASS_*`` environment variables.

This class is the one place every default lives: the API, ``brass worker``, the
worker supervisor of ``brass serve`` and the client commands all read it (the scene
limits' defaults are :class:`kernels.scene.SceneLimits`', so the renderer and the
service cannot disagree).  To add a setting, add one annotated field with its
default and a ``description`` (``docs/service.md`` lists them).

Command-line flags (``brass serve --port ...``) override the environment: they are
passed to :class:`Settings` as keyword arguments, which pydantic-settings ranks above
environment variables.  The API process reads its settings once (``create_app``
receives them); worker processes started by ``brass serve`` get the resolved values
through their environment (:meth:`Settings.worker_environment`), never on their
command line, where ``ps`` would show the database password and the token.
"""

from __future__ import annotations

import json
from functools import cached_property
from pathlib import Path
from typing import Annotated

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from jobs.defaults import JOB_RETENTION_SECONDS, MAX_CONVERT_PIXELS, SCENE_RETENTION_SECONDS
from jobs.tags import parse_tags
from kernels.defaults import DEFAULT_DEVICE_BYTES, DEFAULT_HOST_BYTES
from kernels.error_estimate import EstimateSettings
from kernels.scene import SceneLimits
from service.tokens import is_loopback, token_weakness

__all__ = ["Settings", "is_loopback", "token_weakness"]

MiB = 1 << 20
_SCENE_DEFAULTS = SceneLimits()


class Settings(BaseSettings):
    """Everything ``brass serve``, ``brass worker`` and the client commands can be told."""

    model_config = SettingsConfigDict(env_prefix="BRASS_", extra="ignore", frozen=True)

    # --- where things live
    data_dir: Path = Field(
        Path("./brass-data"),
        description="the SQLite job store and images; with PostgreSQL, this host's caches only",
    )
    database_url: str | None = Field(
        None, description="SQLAlchemy URL of the job store; default sqlite:///DATA_DIR/brass.db"
    )

    # --- the HTTP API
    host: str = Field("127.0.0.1", description="address `brass serve` binds to")
    port: Annotated[int, Field(ge=0, le=65535)] = Field(
        8000, description="port `brass serve` listens on"
    )
    token: SecretStr | None = Field(
        None, description="bearer token every /v1 call must carry; none: no auth, loopback only"
    )
    token_file: Path | None = Field(
        None,
        description="a file holding the token (its first line); used when `token` is not set",
    )
    insecure_bind: bool = Field(False, description="allow a non-loopback --host without a token")

    # --- workers and the queue
    workers: Annotated[int, Field(ge=0, le=64)] = Field(
        1, description="render worker processes `brass serve` starts beside the API"
    )
    lease_seconds: Annotated[float, Field(gt=0)] = Field(
        30.0, description="a running job's lease; a worker that stops renewing it loses the job"
    )
    max_attempts: Annotated[int, Field(ge=1)] = Field(
        3,
        description="claims of a job that may be lost (its worker died or hung) before the "
        "job is failed; set on each job when it is submitted",
    )
    poll_seconds: Annotated[float, Field(gt=0)] = Field(
        0.1,
        description="how often an idle worker looks for a queued job where nothing wakes "
        "it (an in-memory SQLite); also the first backoff after an error",
    )
    idle_poll_seconds: Annotated[float, Field(gt=0)] = Field(
        2.0,
        description="an idle worker is woken at once by a submit (PostgreSQL: "
        "LISTEN/NOTIFY; a SQLite file: a wake-up socket per worker), and looks anyway "
        "this often (for leases that ran out)",
    )
    device: str | None = Field(
        None, description="OpenCL device name substring; default: the best CPU device"
    )
    tile_rows: Annotated[int, Field(ge=1)] | None = Field(
        None,
        description="rows per tile (progress, cancel and shutdown act between tiles); "
        "default: the renderer's (about 262144 pixels a tile)",
    )
    shutdown_grace_seconds: Annotated[float, Field(ge=0)] = Field(
        20.0,
        description="on SIGTERM, how long a worker may go on with its job before it hands it back",
    )
    heartbeat_seconds: Annotated[float, Field(gt=0)] | None = Field(
        None,
        description="at most one lease-extending write per this many seconds; "
        "default: min(0.25, lease_seconds / 4)",
    )
    preview_seconds: Annotated[float, Field(ge=0)] = Field(
        1.0,
        description="a render running this long starts a live preview (GET "
        "/v1/jobs/{id}/preview), written with heartbeats at most this often; a tile's "
        "always",
    )

    # --- farm controls (jobs.routing; docs/service.md "Farm controls")
    worker_tags: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="tags of the workers `brass worker` / `brass serve` start "
        "(comma-separated, e.g. fp64,big): they run only jobs requiring none beyond "
        "these; a worker adds fp64 itself when its device has it",
    )

    # --- images
    image_ttl_seconds: Annotated[float, Field(gt=0)] = Field(
        7 * 24 * 3600.0, description="a finished job's images are deleted this long after it ends"
    )
    expiry_interval_seconds: Annotated[float, Field(gt=0)] = Field(
        60.0, description="how often the API process looks for expired images"
    )
    job_retention_seconds: Annotated[float, Field(gt=0)] | None = Field(
        JOB_RETENTION_SECONDS,
        description="finished jobs are deleted this long after they finished (then 404); "
        "null keeps them",
    )
    scene_retention_seconds: Annotated[float, Field(gt=0)] | None = Field(
        SCENE_RETENTION_SECONDS,
        description="a succeeded job's stored scene is dropped this long after it finished",
    )
    storage_backoff_seconds: Annotated[float, Field(gt=0)] = Field(
        1.0,
        description="after a storage fault a job waits this long before it is claimed "
        "again, doubling with each fault",
    )
    max_storage_backoff_seconds: Annotated[float, Field(gt=0)] = Field(
        300.0, description="the longest a job waits after storage faults"
    )

    # --- latency (jobs.prewarm, jobs.binaries)
    prewarm_variants: Annotated[int, Field(ge=0)] = Field(
        4, description="kernel variants a starting worker readies in the background (0: none)"
    )
    max_program_binary_bytes: Annotated[int, Field(ge=0)] = Field(
        16 * MiB,
        description="largest compiled program shared through the job store (0: share none)",
    )

    # --- geometry cache (prepared meshes and BVHs kept between jobs; kernels/geocache.py)
    geometry_cache_bytes: Annotated[int, Field(ge=0)] = Field(
        DEFAULT_HOST_BYTES,
        description="bytes of prepared geometry (parsed assets, rows and BVHs) kept in "
        "DATA_DIR/geometry-cache for the workers of this host, least recently used "
        "evicted first; 0: no cache",
    )
    device_geometry_bytes: Annotated[int, Field(ge=0)] = Field(
        DEFAULT_DEVICE_BYTES,
        description="bytes of uploaded shapes each worker keeps in device memory for "
        "repeat jobs, least recently used evicted first",
    )

    # --- error estimate (an fp64 re-render of a sample of each fp32 job; kernels/error_budget.py)
    error_estimate: bool = Field(
        True,
        description="estimate each fp32 job's error from an fp64 re-render of a sample of "
        "its pixels (stats.error); false: only jobs with an error budget are estimated",
    )
    error_estimate_block: Annotated[int, Field(ge=1, le=256)] = Field(
        8, description="the estimate's grid takes one pixel per block x block pixels"
    )
    error_estimate_edge_cap: Annotated[int, Field(ge=0, le=1 << 20)] = Field(
        4096, description="at most this many edge pixels are added to the estimate's sample"
    )

    # --- limits
    max_body_bytes: Annotated[int, Field(ge=1)] = Field(
        16 * MiB, description="largest scene document accepted (413 beyond)"
    )
    max_asset_bytes: Annotated[int, Field(ge=1)] = Field(
        256 * MiB, description="largest mesh file POST /v1/assets accepts (413 beyond)"
    )
    max_pixel_samples: Annotated[int, Field(ge=1)] = Field(
        _SCENE_DEFAULTS.max_pixel_samples,
        description="width × height × samples_per_pixel (422 beyond)",
    )
    max_primitives: Annotated[int, Field(ge=1)] = Field(
        _SCENE_DEFAULTS.max_primitives,
        description="spheres + planes + triangles + mesh faces, each shape counted once (422 beyond)",
    )
    max_vertices: Annotated[int, Field(ge=1)] = Field(
        _SCENE_DEFAULTS.max_vertices,
        description="mesh vertices, each shape counted once (422 beyond)",
    )
    max_image_side: Annotated[int, Field(ge=1)] = Field(
        _SCENE_DEFAULTS.max_image_side,
        description="camera.width and camera.height each (422 beyond)",
    )
    max_lights: Annotated[int, Field(ge=0)] = Field(
        _SCENE_DEFAULTS.max_lights, description="lights in a scene (422 beyond)"
    )
    max_materials: Annotated[int, Field(ge=0)] = Field(
        _SCENE_DEFAULTS.max_materials, description="materials a scene defines (422 beyond)"
    )
    # --- animation (kernels/animation.py; docs/scene-format.md "Animation")
    max_frames: Annotated[int, Field(ge=1)] = Field(
        _SCENE_DEFAULTS.max_frames, description="frames of one scene (422 beyond)"
    )
    max_animation_pixel_samples: Annotated[int, Field(ge=1)] = Field(
        _SCENE_DEFAULTS.max_animation_pixel_samples,
        description="frames × width × height × samples_per_pixel of one scene (422 beyond)",
    )
    max_tracks: Annotated[int, Field(ge=0)] = Field(
        _SCENE_DEFAULTS.max_tracks, description="animate tracks of one scene (422 beyond)"
    )
    max_queue: Annotated[int, Field(ge=1)] = Field(
        1000, description="queued jobs beyond which a submission is refused (429)"
    )
    retry_after_seconds: Annotated[int, Field(ge=1)] = Field(
        30, description="the Retry-After of a 429"
    )
    max_convert_pixels: Annotated[int, Field(ge=1)] = Field(
        MAX_CONVERT_PIXELS,
        description="largest image converted on demand to another format (422 beyond; "
        "the stored EXR master is always served)",
    )

    # --- frames and tiles (jobs.tasks; docs/service.md, "Frames")
    tile_threshold: Annotated[int, Field(ge=1)] | None = Field(
        1 << 26,
        description="a frame of more pixels x samples than this is split into tile tasks "
        "(any worker renders each; the last assembles); ?tiled=true tiles any frame",
    )
    frame_tile_rows: Annotated[int, Field(ge=16)] = Field(
        1024, description="rows of each tile task (rounded up to a multiple of 16)"
    )
    max_archive_bytes: Annotated[int, Field(ge=1)] = Field(
        1 << 30,
        description="largest zip/tar of a many-frame job's frames or mp4/webm made on "
        "demand (413 beyond)",
    )
    ffmpeg: str = Field(
        "ffmpeg",
        description="the ffmpeg command that encodes ?format=mp4|webm (Debian's ffmpeg; "
        "501 when it is not installed)",
    )
    video_fps: Annotated[int, Field(ge=1, le=240)] = Field(
        24, description="frames per second of an mp4/webm of a job's frames"
    )
    video_timeout_seconds: Annotated[float, Field(gt=0)] = Field(
        300.0, description="longest an ffmpeg encode may run (then 503)"
    )

    # --- the client commands (brass submit / brass jobs)
    server: str = Field("http://127.0.0.1:8000", description="API base URL the client talks to")

    # --- hardening: Host check, ops endpoints, connection limits (service/guards.py,
    # service/http_server.py; docs/service.md "Limits", "Auth", "Hosts")
    allowed_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="Host header names accepted besides localhost, 127.0.0.1, ::1 and the "
        "bind host (comma-separated; '*.example.org' matches subdomains; '*' any)",
    )
    open_ops: bool | None = Field(
        None,
        description="serve /metrics, /docs, /openapi.json and /healthz details without the "
        "token; default: yes on a loopback bind, no beyond",
    )
    max_connections: Annotated[int, Field(ge=1)] = Field(
        512, description="open connections and requests beyond which uvicorn answers 503"
    )
    keep_alive_seconds: Annotated[int, Field(ge=1)] = Field(
        5, description="an idle keep-alive connection is closed after this long"
    )
    header_timeout_seconds: Annotated[float, Field(gt=0)] = Field(
        10.0, description="a connection whose request line and headers take longer is closed"
    )
    body_timeout_seconds: Annotated[float, Field(gt=0)] = Field(
        60.0, description="a request body that takes longer to arrive is refused (408)"
    )
    max_header_bytes: Annotated[int, Field(ge=1024)] = Field(
        16384, description="request line and headers beyond this size are refused (431)"
    )

    # --- events and webhooks (service/api/routes/events.py, jobs/webhooks.py;
    # docs/service.md "Events and webhooks")
    webhook_secret: SecretStr | None = Field(
        None,
        description="the Standard Webhooks signing secret: 'whsec_' and base64 of 24 to 64 "
        "random bytes; none: ?notify_url= is refused",
    )
    webhook_allowed_schemes: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["https"],
        description="URL schemes a notify_url may have (comma-separated: https, http)",
    )
    webhook_allowed_hosts: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="notify_url hosts (names, addresses or networks like 10.0.0.0/8) "
        "allowed although they are, or resolve to, loopback, private or link-local "
        "addresses (comma-separated); none: only public addresses",
    )
    webhook_deadline_seconds: Annotated[float, Field(gt=0)] = Field(
        86400.0,
        description="a webhook is retried until acknowledged or this long after the job ended",
    )
    webhook_backoff_seconds: Annotated[float, Field(gt=0)] = Field(
        1.0, description="the wait after a webhook's first failed attempt, doubling with each"
    )
    webhook_max_backoff_seconds: Annotated[float, Field(gt=0)] = Field(
        600.0, description="the longest wait between webhook attempts"
    )
    webhook_timeout_seconds: Annotated[float, Field(gt=0, le=60)] = Field(
        10.0, description="one webhook attempt's limit (connect, send, answer)"
    )
    sse_keepalive_seconds: Annotated[float, Field(gt=0)] = Field(
        15.0, description="an event stream with nothing to send gets a comment this often"
    )
    sse_max_streams: Annotated[int, Field(ge=1)] = Field(
        100, description="event streams open at once per API process (503 beyond)"
    )
    sse_max_stream_seconds: Annotated[float, Field(gt=0)] = Field(
        3600.0, description="an event stream is closed after this long (the client resumes)"
    )
    events_retention_seconds: Annotated[float, Field(gt=0)] = Field(
        7 * 24 * 3600.0, description="events are deleted this long after they were written"
    )

    @field_validator("webhook_secret")
    @classmethod
    def _check_secret(cls, value):
        if value is not None:
            from jobs.webhooks import secret_key

            secret_key(value.get_secret_value())  # ValueError naming the fix
        return value

    @field_validator("worker_tags", mode="after")
    @classmethod
    def _check_tags(cls, value: list[str]) -> list[str]:
        return list(parse_tags(value, what="worker_tags"))

    @field_validator(
        "allowed_hosts",
        "worker_tags",
        "webhook_allowed_schemes",
        "webhook_allowed_hosts",
        mode="before",
    )
    @classmethod
    def _split_hosts(cls, value):
        """``a.example,b.example`` from a person, or a JSON list (worker_environment)."""
        if isinstance(value, str) and value.lstrip().startswith("["):
            return json.loads(value)
        if isinstance(value, str):
            return [h.strip() for h in value.split(",") if h.strip()]
        return value

    @cached_property
    def database(self) -> str:
        """The job store's URL: ``database_url`` or a SQLite file in the data directory."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'brass.db').resolve()}"

    @cached_property
    def scene_limits(self) -> SceneLimits:
        return SceneLimits(
            max_pixel_samples=self.max_pixel_samples,
            max_primitives=self.max_primitives,
            max_vertices=self.max_vertices,
            max_image_side=self.max_image_side,
            max_lights=self.max_lights,
            max_materials=self.max_materials,
            max_frames=self.max_frames,
            max_animation_pixel_samples=self.max_animation_pixel_samples,
            max_tracks=self.max_tracks,
        )

    @cached_property
    def token_value(self) -> str | None:
        """The token: ``token``, else the first line of ``token_file``.

        Raises ``ValueError`` naming the setting when the file cannot be read or is empty."""
        if self.token:
            return self.token.get_secret_value()
        if self.token_file is None:
            return None
        try:
            lines = self.token_file.read_text().splitlines()
        except OSError as exc:
            raise ValueError(
                f"token_file: cannot read {self.token_file}: {exc.strerror} "
                "(set BRASS_TOKEN_FILE or --token-file to a readable file)"
            ) from None
        token = lines[0].strip() if lines else ""
        if not token:
            raise ValueError(f"token_file: {self.token_file} is empty (write the token in it)")
        return token

    def worker_options(self) -> dict:
        """The keyword arguments of ``jobs.worker.Worker`` these settings give: a worker
        takes every default from here, none from its own signature."""
        return {
            "device": self.device,
            "lease_seconds": self.lease_seconds,
            "poll_seconds": self.poll_seconds,
            "idle_poll_seconds": self.idle_poll_seconds,
            "heartbeat_seconds": self.heartbeat_seconds,
            "preview_seconds": self.preview_seconds,
            "limits": self.scene_limits,
            "tile_rows": self.tile_rows,
            "shutdown_grace": self.shutdown_grace_seconds,
            "storage_backoff_seconds": self.storage_backoff_seconds,
            "max_storage_backoff_seconds": self.max_storage_backoff_seconds,
            "prewarm_variants": self.prewarm_variants,
            "max_program_binary_bytes": self.max_program_binary_bytes,
            # geometry cache
            "geometry_dir": self.data_dir / "geometry-cache",
            "geometry_cache_bytes": self.geometry_cache_bytes,
            "device_geometry_bytes": self.device_geometry_bytes,
            "tags": tuple(self.worker_tags),
            # error estimate
            "error_estimate": self.estimate_settings(),
        }

    def estimate_settings(self) -> EstimateSettings | None:
        """The worker's ``kernels.error_estimate.EstimateSettings``, or None when off."""
        if not self.error_estimate:
            return None
        return EstimateSettings(block=self.error_estimate_block,
                                edge_cap=self.error_estimate_edge_cap)  # fmt: skip

    def worker_environment(self) -> dict[str, str]:
        """``BRASS_*`` variables that give a child ``brass worker`` these settings.

        The database URL (with its password) travels here, in the environment, which
        only the same user can read, not on the command line, which ``ps`` shows to
        everyone. Workers do not need the API token, so it is left out."""
        # Nor the webhook secret: the API process signs webhooks, workers do not.
        values = self.model_dump(mode="json", exclude={"token", "token_file", "webhook_secret"})
        env = {
            # Lists and objects as JSON, which is how pydantic-settings reads them back.
            f"BRASS_{name.upper()}": json.dumps(v) if isinstance(v, (list, dict)) else str(v)
            for name, v in values.items()
            if v is not None
        }
        env["BRASS_DATABASE_URL"] = self.database
        return env

    def check_bind(self) -> None:
        """Refuse to listen beyond loopback without a token (unless told to) or with a
        guessable one."""
        if is_loopback(self.host):
            return
        if self.token_value:
            if weakness := token_weakness(self.token_value):
                raise ValueError(
                    "the API token (BRASS_TOKEN, BRASS_TOKEN_FILE or --token-file) is too "
                    f"weak for a non-loopback bind: {weakness}"
                )
            return
        if self.insecure_bind:
            return
        raise ValueError(
            f"refusing to bind to {self.host!r} without an API token: set BRASS_TOKEN "
            "(or --token), bind to 127.0.0.1, or pass --insecure-bind"
        )
