"""``brass.Client``: the Brass HTTP API (shared/spec/api.md) from Python.

::

    with brass.Client("http://127.0.0.1:8000", token) as client:
        job = client.submit("scene.json").wait(timeout=60, progress=print)
        Path("out.png").write_bytes(job.image("png"))

A scene's ``file`` meshes are uploaded as assets first (:meth:`Client.upload`,
skipped for files the server has already, asked by hash) and named by their ids
in the scene sent: the server never reads client paths.

Results are the service's own response models (``service.schemas.JobOut``,
``WorkerOut``: pydantic, no FastAPI), so a change of the contract shows up here as
a validation error, not as a missing key later. Every request has a timeout; a 429
or 503 is retried after its ``Retry-After`` (bounded: ``retry_budget`` seconds in
all), other errors raise the typed errors of :mod:`brass.errors`.
"""

from __future__ import annotations

import email.utils
import hashlib
import json
import os
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx

from brass.errors import Unreachable, Unsupported, checked
from brass.job import Job
from service.schemas import JobOut, WorkerOut

__all__ = ["Client", "Job", "JobPage"]  # Job: brass.job, re-exported

RETRY_STATUSES = (429, 503)
# api.md (Revision 2): the media type of each mesh file extension.
MESH_MEDIA_TYPES = {
    ".ply": "model/ply",
    ".obj": "model/obj",
    ".glb": "model/gltf-binary",
    ".gltf": "model/gltf+json",
}


@dataclass
class JobPage:
    """One page of ``GET /v1/jobs``; pass ``next`` as ``cursor=`` for the next one."""

    jobs: list[Job]
    next: str | None


class Client:
    """A Brass server's API.

    ``url`` and ``token`` default to the ``BRASS_SERVER`` and ``BRASS_TOKEN`` /
    ``BRASS_TOKEN_FILE`` settings. ``timeout`` bounds each request (seconds);
    ``retry_budget`` bounds the total time spent waiting out 429/503 answers.
    ``transport`` is httpx's (tests, proxies). Use it as a context manager, or call
    :meth:`close`."""

    def __init__(
        self,
        url: str | None = None,
        token: str | None = None,
        *,
        timeout: float = 30.0,
        retry_budget: float = 60.0,
        transport: httpx.BaseTransport | None = None,
    ):
        if url is None or token is None:
            from service.settings import Settings

            settings = Settings()
            url = url if url is not None else settings.server
            token = token if token is not None else settings.token_value
        self.url = url.rstrip("/")
        self.retry_budget = retry_budget
        headers = {"User-Agent": "brass-client/0.1.0"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self._http = httpx.Client(
            base_url=self.url, headers=headers, timeout=timeout, transport=transport
        )

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    # --- the calls

    def submit(
        self,
        scene: Any,
        *,
        priority: int = 0,
        idempotency_key: str | None = None,
        overrides: Mapping[str, Any] | None = None,
        base_dir: str | os.PathLike | None = None,
        name: str | None = None,
        labels: Mapping[str, str] | None = None,
        requires: Iterable[str] = (),
    ) -> Job:
        """Submit a scene: a path, JSON bytes, a dict or a :class:`brass.Scene`.

        ``overrides`` sets fields by path first (``{"camera.width": 320}``). Each mesh
        ``file`` is uploaded (:meth:`upload`) from ``base_dir`` (default: a path
        scene's folder) and replaced by its asset id. The server validates the scene:
        :class:`~brass.SceneRejected` lists each bad field. ``name``, ``labels`` and
        ``requires`` (tags a worker must carry) are the farm controls'."""
        headers = {"Content-Type": "application/json"}
        if idempotency_key:
            headers["Idempotency-Key"] = idempotency_key
        params = _farm_params(priority, name, labels, requires)
        body = _scene_body(scene, overrides)
        if base_dir is None and isinstance(scene, str | os.PathLike):
            base_dir = Path(scene).parent
        if b'"file"' in body:  # only then can a mesh name a file (cheap test first)
            body = json.dumps(self._with_assets(json.loads(body), base_dir)).encode()
        response = self._request("POST", "/v1/jobs", content=body, headers=headers, params=params)
        return Job(self, JobOut.model_validate(response.json()))

    def upload(self, path: str | os.PathLike) -> str:
        """Store a mesh file on the server (``POST /v1/assets``) unless it has it
        already (``HEAD`` by the file's sha256); its asset id. The media type comes
        from the extension (.ply, .obj, .glb, .gltf); the body is streamed."""
        path = Path(path)
        media = MESH_MEDIA_TYPES.get(path.suffix.lower())
        if media is None:
            raise ValueError(f"{path}: a mesh file ends in {', '.join(MESH_MEDIA_TYPES)}")
        digest = hashlib.sha256()
        with path.open("rb") as f:
            while chunk := f.read(1 << 20):
                digest.update(chunk)
        asset_id = f"sha256:{digest.hexdigest()}"
        if self._send("HEAD", f"/v1/assets/{asset_id}").status_code == 200:
            return asset_id
        with path.open("rb") as f:
            headers = {"Content-Type": media, "Content-Length": str(path.stat().st_size)}
            # Not retried on 429/503: the file object is read once.
            response = checked(
                self._send("POST", "/v1/assets", content=f, headers=headers, retry=False)
            )
        return response.json()["id"]

    def _with_assets(self, doc: dict, base_dir: str | os.PathLike | None) -> dict:
        """``doc`` with each mesh ``file`` uploaded and named by its asset id instead
        (each file once). A file must lie inside ``base_dir``."""
        meshes = [
            obj
            for obj in doc.get("objects") or []
            if isinstance(obj, dict) and isinstance(obj.get("file"), str)
        ]
        if meshes and base_dir is None:
            raise ValueError(
                f"the mesh file {meshes[0]['file']!r} is read beside the scene file: "
                "submit the scene by its path, or pass base_dir"
            )
        # Every file is found before anything is sent: a missing one uploads none.
        paths = {obj["file"]: _inside(Path(base_dir), obj["file"]) for obj in meshes}
        for name, path in paths.items():
            if not path.is_file():
                raise FileNotFoundError(f"no mesh file {name!r} in the scene's folder")
        uploaded = {name: self.upload(path) for name, path in paths.items()}
        for obj in meshes:
            obj["asset"] = uploaded[obj.pop("file")]
        return doc

    def job(self, job_id: str) -> Job:
        """The job with this id (:class:`~brass.NotFound` if there is none)."""
        return Job(self, self._job_info(job_id))

    def jobs(
        self,
        *,
        status: str | None = None,
        limit: int = 50,
        cursor: str | None = None,
        label: Mapping[str, str] | None = None,
        created_after: datetime | None = None,
        created_before: datetime | None = None,
    ) -> JobPage:
        """One page of jobs, newest first, optionally only those in ``status``, with
        every ``key=value`` of ``label``, created after / before these times (naive: UTC)."""
        params: dict[str, Any] = {"limit": limit}
        if status:
            params["status"] = status
        if cursor:
            params["cursor"] = cursor
        if label:
            params["label"] = [f"{k}={v}" for k, v in label.items()]
        for key, when in (("created_after", created_after), ("created_before", created_before)):
            if when is not None:  # RFC 3339 with its offset; a naive time is taken as UTC
                params[key] = (when if when.tzinfo else when.replace(tzinfo=UTC)).isoformat()
        page = self._request("GET", "/v1/jobs", params=params).json()
        jobs = [Job(self, JobOut.model_validate(j)) for j in page["jobs"]]
        return JobPage(jobs, page.get("next"))

    def iter_jobs(
        self, *, status: str | None = None, page_size: int = 100, **filters
    ) -> Iterator[Job]:
        """Every job, newest first, following the pages' cursors (``filters``: those of
        :meth:`jobs`)."""
        cursor = None
        while True:
            page = self.jobs(status=status, limit=page_size, cursor=cursor, **filters)
            yield from page.jobs
            if not page.next:
                return
            cursor = page.next

    def workers(self, *, state: str | None = None) -> list[WorkerOut]:
        """The render workers on the server's job store (``active``, ``lost``, ``stopped``)."""
        params = {"state": state} if state else None
        body = self._request("GET", "/v1/workers", params=params).json()
        return [WorkerOut.model_validate(w) for w in body["workers"]]

    def health(self) -> dict:
        """``GET /healthz``: its body, also when the server says 503 (not retried: the
        503 is the answer)."""
        return self._send("GET", "/healthz", retry=False).json()

    # --- plumbing

    def _job_info(self, job_id: str) -> JobOut:
        if not job_id or "/" in job_id or len(job_id) > 200:
            raise ValueError(f"{job_id!r} is not a job id")
        return JobOut.model_validate(self._request("GET", f"/v1/jobs/{job_id}").json())

    def _post_retry(self, job: Job, failed_frames: bool = False) -> httpx.Response:
        params = {"frames": "failed"} if failed_frames else None
        response = self._send("POST", f"{job.info.links.self}/retry", params=params)
        if response.status_code == 405 or (
            response.status_code == 404 and self._exists(job.id)
        ):  # the job is there, so the 404 is the route's
            raise Unsupported("retry (POST /v1/jobs/{id}/retry)", self.url)
        return checked(response)

    def _exists(self, job_id: str) -> bool:
        response = self._send("GET", f"/v1/jobs/{job_id}")
        return response.status_code == 200

    def _request(self, method: str, url: str, **kw) -> httpx.Response:
        return checked(self._send(method, url, **kw))

    def _send(self, method: str, url: str, *, retry: bool = True, **kw) -> httpx.Response:
        """One call, retried while the server answers 429/503 with time left in
        ``retry_budget`` (each pause: its ``Retry-After``, else 0.5, 1, 2, … s)."""
        deadline = time.monotonic() + self.retry_budget
        backoff = 0.5
        while True:
            try:
                response = self._http.request(method, url, **kw)
            except httpx.HTTPError as exc:
                raise Unreachable(f"cannot reach the server at {self.url}: {exc}") from None
            if not retry or response.status_code not in RETRY_STATUSES:
                return response
            pause = retry_after(response.headers.get("retry-after"))
            pause = backoff if pause is None else pause
            if time.monotonic() + pause > deadline:
                return response
            time.sleep(pause)
            backoff = min(backoff * 2, 10.0)


def _farm_params(priority: int, name, labels, requires) -> dict[str, Any] | None:
    """Submit's query parameters (none at their defaults)."""
    params: dict[str, Any] = {"priority": priority} if priority else {}
    if name is not None:
        params["name"] = name
    if labels:
        params["labels"] = [f"{k}={v}" for k, v in labels.items()]
    if isinstance(requires, str):  # "fp64,big": the API takes one tag a parameter
        requires = requires.split(",")
    if tags := [t.strip() for t in requires if t.strip()]:
        params["requires"] = tags
    return params or None


def _inside(root: Path, name: str) -> Path:
    """``root / name``, which must stay inside ``root`` (links resolved)."""
    root = root.resolve()
    path = (root / name).resolve()
    if not path.is_relative_to(root):
        raise ValueError(f"the mesh file {name!r} leads outside the scene's folder {root}")
    return path


def retry_after(value: str | None) -> float | None:
    """A ``Retry-After`` header in seconds (delay-seconds or an HTTP date), None if absent
    or unreadable."""
    if not value:
        return None
    value = value.strip()
    if value.isdigit():
        return float(value)
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


def _scene_body(scene: Any, overrides: Mapping[str, Any] | None) -> bytes:
    """The request body: the document as given (the server reports its errors), with
    ``overrides`` set by path."""
    from brass.scene import apply_overrides, read_document

    if hasattr(scene, "model_dump"):  # a brass.Scene
        scene = scene.model_dump(mode="json")
    if not overrides and isinstance(scene, bytes | bytearray):
        return bytes(scene)
    doc = read_document(scene)
    if overrides:
        doc = apply_overrides(doc, overrides)
    return json.dumps(doc).encode()
