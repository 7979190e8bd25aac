"""The errors :class:`brass.Client` raises: one type per thing a caller handles differently.

Each message names the job, the field or the setting and, where there is one, the fix.
Nothing here imports httpx, so ``except brass.NotFound`` costs nothing to write.
"""

from __future__ import annotations

__all__ = [
    "ApiError",
    "BrassError",
    "Conflict",
    "NotFound",
    "SceneRejected",
    "ServerBusy",
    "Unauthorized",
    "Unreachable",
    "Unsupported",
    "WaitTimeout",
    "api_error",
    "checked",
]


class BrassError(Exception):
    """Every error of the client."""


class Unreachable(BrassError):
    """No answer from the server (refused, timed out, DNS): nothing was done there."""


class ApiError(BrassError):
    """The server answered with an error status; ``problem`` is its problem document.

    ``errors`` lists ``(path, message)`` for each bad field (a refused scene or query)."""

    def __init__(self, status: int, problem: dict, message: str | None = None):
        self.status = status
        self.problem = problem
        self.errors = [
            (e.get("path") or "", e.get("message") or "")
            for e in problem.get("errors") or []
            if isinstance(e, dict)
        ]
        super().__init__(message or self._text())

    def _text(self) -> str:
        title = self.problem.get("title") or "error"
        detail = self.problem.get("detail") or ""
        text = f"HTTP {self.status} {title}: {detail}".rstrip(": ")
        for path, message in self.errors:
            text += f"\n  {path or '(document)'}: {message}"
        return text


class SceneRejected(ApiError):
    """400, 413, 415 or 422: the request (usually the scene) was refused; see ``errors``."""


class Unauthorized(ApiError):
    """401: no token or a wrong one (``Client(token=…)``, ``BRASS_TOKEN``)."""


class NotFound(ApiError):
    """404: no such job (or it was never on this server)."""


class Conflict(ApiError):
    """409: not in that state (an image of an unfinished job, cancelling a finished one)."""


class ServerBusy(ApiError):
    """429 or 503 still, after the client's bounded retries honouring ``Retry-After``."""


class Unsupported(BrassError):
    """The server has no such route (an older server): ``feature`` names the call."""

    def __init__(self, feature: str, server: str):
        self.feature = feature
        super().__init__(
            f"the server at {server} does not support {feature} "
            "(it answers 404/405 for the route); upgrade the server to use it"
        )


class WaitTimeout(BrassError):
    """``Job.wait(timeout=…)`` ran out; the job goes on on the server. ``job`` is its last state."""

    def __init__(self, job, seconds: float):
        self.job = job
        super().__init__(
            f"job {job.id} is still {job.status} after {seconds:g} s; it goes on on the server"
        )


_BY_STATUS = {
    400: SceneRejected,
    401: Unauthorized,
    404: NotFound,
    409: Conflict,
    413: SceneRejected,
    415: SceneRejected,
    422: SceneRejected,
    429: ServerBusy,
    503: ServerBusy,
}


def api_error(status: int, body: object, text: str = "") -> ApiError:
    """The typed error for an error response (``body``: its parsed JSON, if any)."""
    problem = body if isinstance(body, dict) else {"detail": text[:500] or str(body)}
    return _BY_STATUS.get(status, ApiError)(status, problem)


def checked(response):
    """``response`` (an httpx response) if it succeeded; else its typed error raised."""
    if response.status_code < 400:
        return response
    try:
        body = response.json()
    except ValueError:
        body = None
    raise api_error(response.status_code, body, response.text)
