"""Errors as ``application/problem+json`` (RFC 9457).

Every error the API sends has ``type``, ``title``, ``status``, ``detail`` and
``instance`` (the request path); a bad scene or bad query parameters add
``errors``: ``[{"path": "objects[3].radius", "message": "must be > 0"}]``.

Problem types are tag URIs (RFC 9457 §3.1.1 allows non-resolvable ones), listed in
docs/service.md; errors that need no more than their HTTP status use ``about:blank``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from kernels.scene import FieldError, SceneError
from kernels.scene_errors import format_loc  # the one JSON-path formatter

__all__ = [
    "PROBLEM_JSON",
    "Problem",
    "allowed_methods",
    "install_handlers",
    "problem_response",
    "problem_type",
    "scrub_paths",
]

PROBLEM_JSON = "application/problem+json"
_TYPE_PREFIX = "tag:brass.render,2026:problems/"


def problem_type(name: str) -> str:
    return _TYPE_PREFIX + name


class Problem(Exception):
    """Raise inside a route to answer with a problem document."""

    def __init__(
        self,
        status: int,
        detail: str,
        *,
        type: str | None = None,
        title: str | None = None,
        errors: Iterable[FieldError] | None = None,
        headers: Mapping[str, str] | None = None,
    ):
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.type = problem_type(type) if type else "about:blank"
        self.title = title or HTTPStatus(status).phrase
        self.errors = list(errors) if errors is not None else None
        self.headers = dict(headers or {})


def problem_response(problem: Problem, instance: str | None = None) -> JSONResponse:
    body: dict[str, Any] = {
        "type": problem.type,
        "title": problem.title,
        "status": problem.status,
        "detail": problem.detail,
    }
    if instance:
        body["instance"] = instance
    if problem.errors is not None:
        body["errors"] = [{"path": e.path, "message": e.message} for e in problem.errors]
    return JSONResponse(
        body, status_code=problem.status, headers=problem.headers, media_type=PROBLEM_JSON
    )


def scene_problem(exc: SceneError) -> Problem:
    n = len(exc.errors)
    first = str(exc.errors[0]) if exc.errors else "invalid scene"
    more = f" (and {n - 1} more)" if n > 1 else ""
    return Problem(
        422,
        f"the scene was refused: {first}{more}",
        type="invalid-scene",
        title="Invalid scene document",
        errors=exc.errors,
    )


def _request_validation_problem(exc: RequestValidationError) -> Problem:
    errors = [
        FieldError(format_loc(tuple(e.get("loc", ()))), e.get("msg", "")) for e in exc.errors()
    ]
    detail = "; ".join(str(e) for e in errors) or "the request is not valid"
    return Problem(
        422, detail, type="invalid-request", title="Invalid request parameters", errors=errors
    )


# An absolute path of two or more parts, not inside a word or a relative path.
_ABSOLUTE_PATH = re.compile(r"(?<![\w/.~-])(?:/[^\s/'\"`:;,()<>\[\]{}]+){2,}")


def job_not_found(job_id: str) -> Problem:
    """The 404 of a job id the store does not have (the dashboard reads its type)."""
    return Problem(404, f"no job with id {job_id!r}", type="job-not-found", title="Job not found")


def body_too_large(what: str, limit: int, setting: str) -> Problem:
    """The 413 of a request body past ``limit`` bytes, naming the setting that sets it."""
    return Problem(
        413,
        f"{what} exceeds the limit of {limit} bytes ({setting})",
        type="body-too-large",
        title="Request body too large",
    )


def scrub_paths(text: str) -> str:
    """``text`` with each absolute path cut to its last part ("/srv/brass/x.exr" ->
    "…/x.exr"): errors sent to clients keep the file's name, not the server's layout
    (the server log keeps the whole text)."""
    return _ABSOLUTE_PATH.sub(lambda m: "…/" + m.group().rsplit("/", 1)[1], text)


_METHODS = ("DELETE", "GET", "PATCH", "POST", "PUT")


def allowed_methods(request: Request) -> str:
    """The ``Allow`` header for ``request``'s path: each method some route answers
    there fully (Starlette names only the first matching route's), HEAD with GET.
    Asked of the routes per method, as included routers are not flattened."""
    scope = {k: v for k, v in request.scope.items() if k not in ("route", "endpoint")}
    routes = request.app.router.routes
    methods = {
        m
        for m in _METHODS
        if any(r.matches({**scope, "method": m})[0] is Match.FULL for r in routes)
    }
    if "GET" in methods:
        methods.add("HEAD")
    return ", ".join(sorted(methods))


def install_handlers(app: FastAPI) -> None:
    """Answer every error, FastAPI's own included, with problem+json."""

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem):
        return problem_response(exc, request.url.path)

    @app.exception_handler(SceneError)
    async def _scene(request: Request, exc: SceneError):
        return problem_response(scene_problem(exc), request.url.path)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        return problem_response(_request_validation_problem(exc), request.url.path)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).phrase
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no such resource: {request.url.path}"
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:
            headers["Allow"] = allowed_methods(request)
            detail = f"{request.method} is not allowed on {request.url.path}; allowed: {headers['Allow']}"
        problem = Problem(exc.status_code, detail, headers=headers)
        return problem_response(problem, request.url.path)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        problem = Problem(500, f"internal error: {type(exc).__name__}")
        return problem_response(problem, request.url.path)
