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
import queue
import re
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx

from brass.errors import Unreachable, Unsupported, WaitTimeout, api_error
from service.schemas import JobOut, WorkerOut

__all__ = ["Client", "Job", "JobPage"]

FINISHED = ("succeeded", "failed", "cancelled")
RETRY_STATUSES = (429, 503)
_SAFE_ID = re.compile(r"[A-Za-z0-9_-]{1,128}")
# api.md (Revision 2): the media type of each mesh file extension.
MESH_MEDIA_TYPES = {
    ".ply": "model/ply",
    ".obj": "model/obj",
    ".glb": "model/gltf-binary",
    ".gltf": "model/gltf+json",
}


class Job:
    """A job on a server: its last known state (``info``, a ``JobOut``) and its actions.

    ``id``, ``status``, ``progress``, ``error`` and ``stats`` read ``info``;
    :meth:`refresh` fetches it again."""

    def __init__(self, client: Client, info: JobOut):
        self.client = client
        self.info = info

    id = property(lambda self: self.info.id)
    status = property(lambda self: str(self.info.status))
    progress = property(lambda self: self.info.progress)
    error = property(lambda self: self.info.error)
    stats = property(lambda self: self.info.stats.model_dump(exclude_unset=True)
                     if self.info.stats else {})  # fmt: skip

    @property
    def finished(self) -> bool:
        return self.status in FINISHED

    def __repr__(self) -> str:
        return f"<brass.Job {self.id} {self.status} {self.progress:.0%}>"

    def _update(self, response: httpx.Response) -> Job:
        self.info = JobOut.model_validate(response.json())
        return self

    def refresh(self) -> Job:
        return self._update(self.client._request("GET", self.info.links.self))

    def wait(
        self,
        *,
        timeout: float | None = None,
        progress: Callable[[Job], None] | None = None,
        interval: float = 0.2,
        max_interval: float = 2.0,
        follow: bool = True,
    ) -> Job:
        """Wait until the job has finished (any of succeeded, failed, cancelled).

        Follows the job's event stream (``GET /v1/jobs/{id}/events``, Server-Sent
        Events), reconnecting with ``Last-Event-ID`` after a dropped connection; where
        the server has no stream (or ``follow`` is False, or the server refuses one
        more stream) it polls instead, the pause growing from ``interval`` to
        ``max_interval``. ``progress(job)`` is called with each state seen, the first
        and last included, and again after ``max_interval`` seconds without news. Raises :class:`WaitTimeout` after ``timeout`` seconds
        (None: no limit); the job goes on on the server. A server that stops
        answering (a restart) is waited for up to the client's ``retry_budget``
        before :class:`~brass.Unreachable` is raised: its jobs are durable."""
        deadline = None if timeout is None else time.monotonic() + timeout
        if progress is not None:
            progress(self)
        if follow and not self.finished and self._follow(deadline, timeout, progress, max_interval):
            return self
        return self._poll(deadline, timeout, progress, interval, max_interval)

    def _follow(self, deadline, timeout, progress, tick: float) -> bool:
        """Follow the stream until the job has finished: True then; False where the
        server gives no stream (poll instead). A thread reads the stream; this one
        keeps the deadline and calls ``progress`` again after ``tick`` seconds of
        silence (a queued job sends nothing)."""
        items: queue.Queue = queue.Queue()
        stop = threading.Event()
        responses: list[httpx.Response] = []
        reader = threading.Thread(
            target=self._read_stream, args=(items, stop, responses), daemon=True
        )
        reader.start()
        try:
            while True:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    raise WaitTimeout(self, timeout)
                try:
                    item = items.get(timeout=tick if left is None else min(tick, left))
                except queue.Empty:
                    if progress is not None:
                        progress(self)  # the same state, later
                    continue
                if item is None:
                    return False
                if isinstance(item, BaseException):
                    raise item
                if self._on_event(*item, progress):
                    return True
        finally:
            stop.set()
            for response in responses:
                response.close()  # ends the reader's blocking read

    def _read_stream(self, items: queue.Queue, stop: threading.Event, responses: list) -> None:
        """Put each event's ``(kind, data)`` in ``items``, reconnecting with
        Last-Event-ID; then None (no stream: poll) or the error that ends the wait."""
        from httpx_sse import connect_sse

        last_id, lost_since = None, None
        while not stop.is_set():
            headers = {"Last-Event-ID": last_id} if last_id is not None else {}
            try:
                # Keep-alive comments come every 15 s or so: a longer silence is a dead link.
                with connect_sse(
                    self.client._http,
                    "GET",
                    self.info.links.self + "/events",
                    headers=headers,
                    timeout=httpx.Timeout(30.0, read=60.0),
                ) as source:
                    responses.append(source.response)
                    if source.response.status_code != 200:
                        items.put(_refusal(source.response))
                        return
                    lost_since = None
                    for sse in source.iter_sse():
                        last_id = sse.id or last_id
                        items.put((sse.event, sse.data))
            except (httpx.HTTPError, httpx.StreamError) as exc:
                if stop.is_set():
                    return  # the waiter closed the stream
                lost_since = lost_since or time.monotonic()
                if time.monotonic() - lost_since > self.client.retry_budget:
                    items.put(Unreachable(f"lost the event stream of job {self.id}: {exc}"))
                    return
                time.sleep(0.5)

    def _on_event(self, kind: str, data: str, progress) -> bool:
        """Apply one event; True once the job has finished (then fetched whole)."""
        if kind == "progress":
            value = json.loads(data).get("progress")
            if isinstance(value, int | float):
                self.info = self.info.model_copy(update={"progress": float(value)})
        elif kind == "status":
            self.refresh()  # status changes are few: fetch the whole job (stats, error)
        else:
            return False
        if progress is not None:
            progress(self)
        return self.finished

    def _poll(self, deadline, timeout, progress, interval, max_interval) -> Job:
        lost_since = None
        while not self.finished:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise WaitTimeout(self, timeout)
            time.sleep(max(0.0, interval if left is None else min(interval, left)))
            interval = min(interval * 1.25, max_interval)
            try:
                self.refresh()
                lost_since = None
            except Unreachable:
                lost_since = lost_since or time.monotonic()
                if time.monotonic() - lost_since > self.client.retry_budget:
                    raise
                continue
            if progress is not None:
                progress(self)
        return self

    def image(self, format: str | None = None) -> bytes:
        """The image's bytes in ``format`` (png, exr, tiff, jpg; None: the scene's
        ``output.format``). :class:`~brass.Conflict` unless the job has succeeded."""
        return self._image_response(format).content

    def save(self, path: str | os.PathLike | None = None, format: str | None = None) -> Path:
        """Download the image to ``path``, whole or not at all; the path written.

        The format is ``format``, else ``path``'s extension's; with no ``path``, the
        scene's ``output.format`` into ``<job id>.<ext>`` in the current directory."""
        from kernels.files import atomic_write
        from kernels.formats import FORMATS, format_from_path

        if path is not None and format is None:
            format = format_from_path(os.fspath(path))
        response = self._image_response(format)
        if path is None:
            if not _SAFE_ID.fullmatch(self.id):
                raise ValueError(f"job id {self.id!r} is not usable as a file name; give a path")
            media = response.headers.get("content-type", "").split(";")[0].strip()
            ext = next((f.extension for f in FORMATS.values() if f.content_type == media), "")
            path = f"{self.id}{ext or '.img'}"
        atomic_write(path, response.content, durable=False)
        return Path(path)

    def preview(self, frame: int | None = None) -> bytes:
        """A PNG (RGBA, at most 512 pixels a side) of the frame rendering now, or of
        ``frame``: its finished rows so far, the rest transparent."""
        url = f"{self.info.links.self}/preview"  # api.md's links are self and image only
        params = {"frame": frame} if frame is not None else None
        return self.client._request("GET", url, params=params).content

    def _image_response(self, format: str | None) -> httpx.Response:
        params = {"format": format} if format else None
        return self.client._request("GET", self.info.links.image, params=params)

    def cancel(self) -> Job:
        """Cancel: a queued job never starts, a running one stops within one tile.
        :class:`~brass.Conflict` if it had already finished."""
        return self._update(self.client._request("DELETE", self.info.links.self))

    def retry(self, *, failed_frames: bool = False) -> Job:
        """Queue a failed or cancelled job again (``POST /v1/jobs/{id}/retry``, api.md
        revision 2); with ``failed_frames`` only its failed frames.
        :class:`~brass.Unsupported` where the server lacks the route,
        :class:`~brass.Conflict` for a job in another state."""
        return self._update(self.client._post_retry(self, failed_frames))

    def set_priority(self, priority: int) -> Job:
        """Change a queued or running job's priority (``PATCH /v1/jobs/{id}``);
        :class:`~brass.Conflict` once it has finished."""
        body = json.dumps({"priority": int(priority)}).encode()
        headers = {"Content-Type": "application/json"}
        return self._update(
            self.client._request("PATCH", self.info.links.self, content=body, headers=headers)
        )

    @property
    def waiting(self) -> str | None:
        """Why no live worker can run this queued job (as last fetched), or None."""
        return self.info.waiting.reason if self.info.waiting else None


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
            response = _checked(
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
        return _checked(response)

    def _exists(self, job_id: str) -> bool:
        response = self._send("GET", f"/v1/jobs/{job_id}")
        return response.status_code == 200

    def _request(self, method: str, url: str, **kw) -> httpx.Response:
        return _checked(self._send(method, url, **kw))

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


def _refusal(response: httpx.Response) -> BaseException | None:
    """What a refused event stream means: an unknown job's error, else None (poll)."""
    response.read()
    if response.status_code == 404 and "job-not-found" in response.text:
        try:
            _checked(response)
        except Exception as exc:  # the typed error, raised by the waiting thread
            return exc
    return None


def _checked(response: httpx.Response) -> httpx.Response:
    if response.status_code < 400:
        return response
    try:
        body = response.json()
    except ValueError:
        body = None
    raise api_error(response.status_code, body, response.text)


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
