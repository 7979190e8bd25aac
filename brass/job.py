"""``brass.Job``: one job on a Brass server, as :meth:`brass.Client.submit` and
:meth:`brass.Client.job` return it: its state (refreshed on demand), waiting for it
(following its event stream, or polling), its image and live preview, and the
actions on it (cancel, retry, priority)."""

from __future__ import annotations

import json
import os
import queue
import re
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import httpx

from brass.errors import Unreachable, WaitTimeout, checked
from service.schemas import JobOut

if TYPE_CHECKING:
    from brass.client import Client

__all__ = ["FINISHED", "Job"]

FINISHED = ("succeeded", "failed", "cancelled")
_SAFE_ID = re.compile(r"[A-Za-z0-9_-]{1,128}")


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

    def save_preview(self, path: str | os.PathLike | None = None, frame: int | None = None) -> Path:
        """Write :meth:`preview` to ``path`` (default ``<job id>-preview.png`` in the
        current directory), whole or not at all; the path written."""
        from kernels.files import atomic_write

        if path is None:
            if not _SAFE_ID.fullmatch(self.id):
                raise ValueError(f"job id {self.id!r} is not usable as a file name; give a path")
            path = f"{self.id}-preview.png"
        atomic_write(path, self.preview(frame), durable=False)
        return Path(path)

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


def _refusal(response: httpx.Response) -> BaseException | None:
    """What a refused event stream means: an unknown job's error, else None (poll)."""
    response.read()
    if response.status_code == 404 and "job-not-found" in response.text:
        try:
            checked(response)
        except Exception as exc:  # the typed error, raised by the waiting thread
            return exc
    return None
