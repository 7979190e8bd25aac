"""uvicorn as ``brass serve`` runs it: :func:`uvicorn_config` and its HTTP protocol.

uvicorn's h11 protocol has a keep-alive timeout but no bound on how long a client
may take to send a request's line and headers (a client trickling a byte a second
holds its connection for ever), and it answers a request h11 cannot parse (say
``Content-Length: -1``) with text/plain. :class:`BrassH11Protocol` adds the header
deadline and answers such requests with problem+json. The body's deadline is an
ASGI middleware (``service.guards.BodyDeadline``): the app reads the body.
"""

from __future__ import annotations

import asyncio
import json

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.problems import PROBLEM_JSON
from service.settings import Settings

__all__ = ["BrassH11Protocol", "uvicorn_config"]


def _protocol_class(header_timeout: float, max_header_bytes: int) -> type[H11Protocol]:
    """:class:`BrassH11Protocol` bound to the settings (uvicorn instantiates it itself)."""
    return type(
        "BrassH11Protocol",
        (BrassH11Protocol,),
        {"header_timeout": header_timeout, "max_header_bytes": max_header_bytes},
    )


class BrassH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a deadline for each request's line and headers.

    The deadline is armed when a connection opens and when the first bytes of a
    following request arrive on a kept-alive one (uvicorn's keep-alive timer covers
    the idle time in between), and disarmed once h11 has parsed the headers.
    """

    header_timeout: float = 10.0
    max_header_bytes: int = 16384
    _header_deadline: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_header_deadline()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        # h11 leaves IDLE once it has parsed a request's headers (in handle_events above).
        if self.conn.their_state is h11.IDLE:
            if self._header_deadline is None and not self.transport.is_closing():
                self._arm_header_deadline()
        else:
            self._disarm_header_deadline()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_header_deadline()
        super().connection_lost(exc)

    def _arm_header_deadline(self) -> None:
        self._header_deadline = self.loop.call_later(self.header_timeout, self._headers_too_slow)

    def _disarm_header_deadline(self) -> None:
        if self._header_deadline is not None:
            self._header_deadline.cancel()
            self._header_deadline = None

    def _headers_too_slow(self) -> None:
        self._header_deadline = None
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            self.logger.info(
                "closing a connection whose request headers took over %s s", self.header_timeout
            )
            self.transport.close()

    def send_400_response(self, msg: str) -> None:
        """A request h11 refused (bad framing, a malformed or oversized header) as problem+json."""
        detail = (
            "the request is not valid HTTP/1.1: check Content-Length (a decimal number of "
            "bytes), Transfer-Encoding and the header syntax; the request line and headers "
            f"may have at most {self.max_header_bytes} bytes (max_header_bytes)"
        )
        body = json.dumps(
            {"type": "about:blank", "title": "Bad Request", "status": 400, "detail": detail}
        ).encode()
        headers = [
            (b"content-type", PROBLEM_JSON.encode()),
            (b"content-length", str(len(body)).encode()),
            (b"connection", b"close"),
        ]
        # Written raw: the connection closes after it, so h11's view of it no longer matters.
        head = b"HTTP/1.1 400 Bad Request\r\n" + b"".join(
            k + b": " + v + b"\r\n" for k, v in headers
        )
        self.transport.write(head + b"\r\n" + body)
        self.transport.close()


def uvicorn_config(app, settings: Settings, **kw) -> uvicorn.Config:
    """uvicorn's configuration for ``app`` under ``settings``' limits; ``kw`` (log level,
    access log, graceful shutdown) goes to :class:`uvicorn.Config` as is."""
    return uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        http=_protocol_class(settings.header_timeout_seconds, settings.max_header_bytes),
        limit_concurrency=settings.max_connections,
        timeout_keep_alive=settings.keep_alive_seconds,
        h11_max_incomplete_event_size=settings.max_header_bytes,
        **kw,
    )
