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


def _protocol_class(settings: Settings) -> type[H11Protocol]:
    """:class:`BrassH11Protocol` bound to the settings (uvicorn instantiates it itself)."""
    return type(
        "BrassH11Protocol",
        (BrassH11Protocol,),
        {
            "header_timeout": settings.header_timeout_seconds,
            "max_header_bytes": settings.max_header_bytes,
            "max_connections": settings.max_connections,
        },
    )


def _raw_problem(status: int, title: str, detail: str, extra: list[tuple[bytes, bytes]]) -> bytes:
    """A whole HTTP/1.1 problem+json response that closes the connection, as bytes:
    for answers given outside h11's framing (the connection closes right after)."""
    body = json.dumps(
        {"type": "about:blank", "title": title, "status": status, "detail": detail}
    ).encode()
    headers = [
        (b"content-type", PROBLEM_JSON.encode()),
        (b"content-length", str(len(body)).encode()),
        (b"connection", b"close"),
        *extra,
    ]
    head = f"HTTP/1.1 {status} {title}\r\n".encode()
    head += b"".join(k + b": " + v + b"\r\n" for k, v in headers)
    return head + b"\r\n" + body


class BrassH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a deadline for each request's line and headers.

    The deadline is armed when a connection opens and when the first bytes of a
    following request arrive on a kept-alive one (uvicorn's keep-alive timer covers
    the idle time in between), and disarmed once h11 has parsed the headers.
    """

    header_timeout: float = 10.0
    max_header_bytes: int = 16384
    max_connections: int = 512
    _header_deadline: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self.max_connections:
            # Refused at once, before it can hold a slot (uvicorn's own limit answers
            # text/plain, and only once a request has arrived).
            detail = (
                f"the server has {self.max_connections} connections open "
                "(max_connections); try again shortly"
            )
            self.connections.discard(self)  # refused: it holds no slot while it lingers
            extra = [(b"retry-after", b"1")]
            self._answer_and_close(_raw_problem(503, "Service Unavailable", detail, extra))
            return
        self._arm_header_deadline()

    _answered = False
    LINGER_SECONDS = 1.0

    def _answer_and_close(self, response: bytes) -> None:
        """Send ``response`` and close, reading (and dropping) what the client still
        sends for a moment first: closing with its request unread would reset the
        connection, and the client might lose the answer."""
        self._answered = True
        self._disarm_header_deadline()
        self.transport.write(response)
        if self.transport.can_write_eof():
            self.transport.write_eof()
        self.loop.call_later(self.LINGER_SECONDS, self.transport.close)

    def data_received(self, data: bytes) -> None:
        if self._answered:
            return
        if self.conn.their_state is h11.IDLE and self._headers_too_large(data):
            detail = (
                f"the request line and headers exceed {self.max_header_bytes} bytes "
                "(max_header_bytes)"
            )
            title = "Request Header Fields Too Large"
            self._answer_and_close(_raw_problem(431, title, detail, []))
            return
        super().data_received(data)
        # h11 leaves IDLE once it has parsed a request's headers (in handle_events above).
        if self.conn.their_state is h11.IDLE:
            if self._header_deadline is None and not self.transport.is_closing():
                self._arm_header_deadline()
        else:
            self._disarm_header_deadline()

    def _headers_too_large(self, data: bytes) -> bool:
        """Whether the request being received has more than ``max_header_bytes`` before
        its blank line. (h11's own limit applies only while a request is incomplete:
        headers that arrive whole in one read pass it at any size.)"""
        pending = self.conn.trailing_data[0] + data
        limit = self.max_header_bytes
        return len(pending) > limit and pending.find(b"\r\n\r\n", 0, limit + 4) == -1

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
        self._answer_and_close(_raw_problem(400, "Bad Request", detail, []))


def uvicorn_config(app, settings: Settings, **kw) -> uvicorn.Config:
    """uvicorn's configuration for ``app`` under ``settings``' limits; ``kw`` (log level,
    access log, graceful shutdown) goes to :class:`uvicorn.Config` as is."""
    return uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        http=_protocol_class(settings),
        # A backstop: BrassH11Protocol refuses connections beyond max_connections first.
        limit_concurrency=settings.max_connections + 1,
        timeout_keep_alive=settings.keep_alive_seconds,
        h11_max_incomplete_event_size=settings.max_header_bytes,
        **kw,
    )
