"""The ASGI middleware between uvicorn and the routes: which Host names are served,
who may read the operational endpoints, which query parameters a route takes, how long
a body may take, HEAD, and 500s.

Each is a plain ASGI middleware (not ``BaseHTTPMiddleware``, which buffers and
copies every request). :func:`install` adds them to an app in their order.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import re
import socket
import urllib.parse
from dataclasses import dataclass

from starlette.datastructures import Headers, QueryParams
from starlette.routing import compile_path
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from kernels.scene_errors import FieldError
from service.api.deps import token_matches
from service.problems import Problem, problem_response
from service.settings import Settings, is_loopback

__all__ = ["DOCS_STATIC", "allowed_hosts", "install", "ops_open"]

log = logging.getLogger("brass.service")

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
_WILDCARD_BINDS = ("0.0.0.0", "::", "")
# Where /docs and /redoc load their scripts, style sheet and icon from (service.main).
DOCS_STATIC = "/docs/static"


def allowed_hosts(settings: Settings) -> list[str]:
    """The Host names served: loopback, the bind host and ``allowed_hosts``. A wildcard
    bind (0.0.0.0, ::) adds this machine's host name, its fully qualified name and the
    addresses the name resolves to (what a load balancer's health check may send)."""
    names = [*LOOPBACK_NAMES, *settings.allowed_hosts]
    if settings.host in _WILDCARD_BINDS:
        names += [socket.gethostname(), socket.getfqdn()]
        with contextlib.suppress(OSError):
            names += socket.gethostbyname_ex(socket.gethostname())[2]
    else:
        names.append(settings.host)
    return sorted({n.strip("[]").lower() for n in names if n})


def ops_open(settings: Settings) -> bool:
    """Whether /metrics, /docs, /openapi.json and the details of /healthz need no token."""
    if settings.token_value is None:
        return True  # nothing to ask for: /v1 is open too (loopback or --insecure-bind)
    if settings.open_ops is not None:
        return settings.open_ops
    return is_loopback(settings.host)


def _host_name(value: str | None) -> str | None:
    """The name in a Host header ("[::1]:8000" -> "::1"), or None if it is not one."""
    if not value or any(c in value for c in "/?#@\\ "):
        return None
    try:
        parts = urllib.parse.urlsplit("//" + value)
        parts.port  # noqa: B018 -- raises ValueError for a port that is not a number
    except ValueError:
        return None
    return parts.hostname


class HostGuard:
    """Refuse (400) a request whose Host header names no host this server is meant to
    answer to: a page on another site that has its name resolve to 127.0.0.1 (DNS
    rebinding) sends its own name. Starlette's TrustedHostMiddleware does the same
    check but answers text/plain without naming the setting to change."""

    def __init__(self, app: ASGIApp, hosts: list[str]):
        self.app = app
        self.any = "*" in hosts
        self.exact = {h for h in hosts if not h.startswith("*.")}
        self.suffixes = tuple(h[1:] for h in hosts if h.startswith("*."))

    def allows(self, name: str | None) -> bool:
        if self.any:
            return True
        return name is not None and (name in self.exact or name.endswith(self.suffixes))

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        value = Headers(scope=scope).get("host")
        if self.allows(_host_name(value)):
            return await self.app(scope, receive, send)
        problem = Problem(
            400,
            f"this server does not answer to the Host {value!r}; its operator can add the "
            "name to allowed_hosts (BRASS_ALLOWED_HOSTS)",
            type="host-not-allowed",
            title="Host not allowed",
        )
        await problem_response(problem, scope["path"])(scope, receive, send)


class HeadAsGet:
    """Answer HEAD wherever GET is answered (RFC 9110 §9.3.2): the GET's status and
    headers, Content-Length included, without the body."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "HEAD":
            return await self.app(scope, receive, send)

        async def send_headers_only(message: Message) -> None:
            if message["type"] == "http.response.body":
                message = {**message, "body": b""}
            await send(message)

        await self.app({**scope, "method": "GET"}, receive, send_headers_only)


class OpsGuard:
    """With a token and the operational endpoints closed (:func:`ops_open`): /metrics,
    /docs, /redoc and /openapi.json need the token (401), and /healthz without it
    answers only ``{"status": …}`` and its status code (for load balancers). The
    docs pages' assets under :data:`DOCS_STATIC` follow the pages."""

    CLOSED = ("/metrics", "/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json")

    def __init__(self, app: ASGIApp, settings: Settings):
        self.app = app
        self.settings = settings
        self.open = ops_open(settings)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        guarded = path in (*self.CLOSED, "/healthz") or path.startswith(DOCS_STATIC + "/")
        if self.open or scope["type"] != "http" or not guarded:
            return await self.app(scope, receive, send)
        if token_matches(self.settings, Headers(scope=scope).get("authorization")):
            return await self.app(scope, receive, send)
        if path == "/healthz":
            return await self.app(scope, receive, _status_only(send))
        problem = Problem(
            401,
            f"{path} needs the API token on this server: send 'Authorization: Bearer "
            "<token>' (or its operator sets open_ops, BRASS_OPEN_OPS)",
            type="unauthorized",
            headers={"WWW-Authenticate": 'Bearer realm="brass"'},
        )
        await problem_response(problem, path)(scope, receive, send)


def _status_only(send: Send) -> Send:
    """A ``send`` that keeps only the ``status`` member of a JSON response body."""
    start: Message | None = None
    chunks: list[bytes] = []

    async def send_status(message: Message) -> None:
        nonlocal start
        if message["type"] == "http.response.start":
            start = message
            return
        if message["type"] != "http.response.body" or start is None:
            return await send(message)
        chunks.append(message.get("body", b""))
        if message.get("more_body", False):
            return
        try:
            status = json.loads(b"".join(chunks)).get("status")
        except (ValueError, AttributeError):
            status = None
        body = json.dumps({"status": status}).encode()
        headers = [(k, v) for k, v in start.get("headers", []) if k.lower() != b"content-length"]
        headers.append((b"content-length", str(len(body)).encode()))
        await send({**start, "headers": headers})
        await send({"type": "http.response.body", "body": body})

    return send_status


@dataclass(frozen=True)
class _Operation:
    """One operation of the OpenAPI document: what KnownQuery compares a request with."""

    method: str
    template: str
    regex: re.Pattern
    query: frozenset[str]
    secured: bool


def _operations(doc: dict) -> list[_Operation]:
    out = []
    for template, operations in doc.get("paths", {}).items():
        regex = compile_path(template)[0]
        for method, op in operations.items():
            names = {p["name"] for p in op.get("parameters", []) if p.get("in") == "query"}
            secured = bool(op.get("security", doc.get("security")))
            out.append(_Operation(method.upper(), template, regex, frozenset(names), secured))
    return out


class KnownQuery:
    """Refuse (422) a query parameter the operation does not declare in the app's
    OpenAPI document: a misspelt ``?stauts=failed`` would otherwise be ignored and list
    every job. An operation that needs the token is left to refuse a request without
    it (401) first. Paths and methods the document does not list pass (404, 405)."""

    def __init__(self, app: ASGIApp, settings: Settings):
        self.app = app
        self.settings = settings
        self.operations: list[_Operation] | None = None

    def _operation(self, scope: Scope) -> _Operation | None:
        if self.operations is None:  # the document is complete only once routes are in
            self.operations = _operations(scope["app"].openapi())
        for op in self.operations:
            if op.method == scope["method"] and op.regex.match(scope["path"]):
                return op
        return None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not scope.get("query_string"):
            return await self.app(scope, receive, send)
        op = self._operation(scope)
        names = dict.fromkeys(QueryParams(scope["query_string"]))
        unknown = [n for n in names if op is not None and n not in op.query]
        authorization = Headers(scope=scope).get("authorization")
        if not unknown or (op.secured and not token_matches(self.settings, authorization)):
            return await self.app(scope, receive, send)
        where = f"{op.method} {op.template}"
        takes = ", ".join(sorted(op.query)) or "no query parameters"
        problem = Problem(
            422,
            f"unknown query parameter {', '.join(map(repr, unknown))}: {where} takes {takes}",
            type="invalid-request",
            title="Invalid request parameters",
            errors=[
                FieldError(f"query.{n}", f"is not a parameter of {where}; it takes {takes}")
                for n in unknown
            ],
        )
        await problem_response(problem, scope["path"])(scope, receive, send)


class BodyDeadline:
    """Refuse (408, connection closed) a request whose body has not fully arrived
    ``seconds`` after the request started: a client trickling its body would
    otherwise hold a connection and a request slot as long as it likes."""

    def __init__(self, app: ASGIApp, seconds: float):
        self.app = app
        self.seconds = seconds

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        deadline = asyncio.get_running_loop().time() + self.seconds
        body_done = False

        async def receive_in_time() -> Message:
            nonlocal body_done
            if body_done:  # after the body only a disconnect can come: no bound on that
                return await receive()
            try:
                async with asyncio.timeout_at(deadline):
                    message = await receive()
            except TimeoutError:
                raise Problem(
                    408,
                    f"the request body did not arrive within {self.seconds:g} s "
                    "(body_timeout_seconds)",
                    type="body-timeout",
                    title="Request body too slow",
                    headers={"Connection": "close"},
                ) from None
            body_done = message["type"] != "http.request" or not message.get("more_body")
            return message

        await self.app(scope, receive_in_time, send)


class InternalErrors:
    """Answer an exception no handler took with a 500 problem and keep the connection:
    Starlette's outermost handler re-raises after answering, and uvicorn then closes
    the connection. The traceback goes to the server log, not to the client."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started = False

        async def watch(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, watch)
        except Exception as exc:
            if started:
                raise
            log.exception("internal error answering %s %s", scope["method"], scope["path"])
            problem = Problem(500, f"internal error: {type(exc).__name__}")
            await problem_response(problem, scope["path"])(scope, receive, send)


def install(app, settings: Settings) -> None:
    """Add the middleware to ``app``, outermost first: Host, HEAD, ops, known query
    parameters, body deadline, internal errors (Starlette's ``add_middleware`` puts each
    one outside the last)."""
    app.add_middleware(InternalErrors)
    app.add_middleware(BodyDeadline, seconds=settings.body_timeout_seconds)
    app.add_middleware(KnownQuery, settings=settings)
    app.add_middleware(OpsGuard, settings=settings)
    app.add_middleware(HeadAsGet)
    app.add_middleware(HostGuard, hosts=allowed_hosts(settings))
