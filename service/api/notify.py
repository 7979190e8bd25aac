"""The ``?notify_url=`` submit parameter (docs/service.md "Events and webhooks"): a
webhook target, refused at submit unless this server signs webhooks and the URL's
scheme and host pass :func:`jobs.webhooks.check_url`."""

from __future__ import annotations

from typing import Annotated

from fastapi import Query

from jobs.webhooks import MAX_URL_LENGTH, check_url
from kernels.scene import FieldError
from service.problems import Problem
from service.settings import Settings

__all__ = ["NotifyUrl", "check_notify_url"]

NotifyUrl = Annotated[
    str | None,
    Query(
        max_length=MAX_URL_LENGTH,
        description="POST the job's terminal status here (a signed webhook, retried "
        "until a 2xx); scheme and host must pass the server's allow-lists",
    ),
]


def check_notify_url(settings: Settings, url: str) -> None:
    """422 naming ``query.notify_url`` and the fix, unless a webhook may go to ``url``
    (resolves its host: call it off the event loop)."""
    if settings.webhook_secret is None:
        problem = "notify_url: this server sends no webhooks: its webhook_secret setting is not set"
    else:
        try:
            check_url(
                url,
                schemes=settings.webhook_allowed_schemes,
                allowed_hosts=settings.webhook_allowed_hosts,
            )
            return
        except ValueError as exc:
            problem = str(exc)  # "notify_url: ..."
    raise Problem(
        422,
        problem,
        type="invalid-request",
        title="Invalid request parameters",
        errors=[FieldError("query.notify_url", problem)],
    )
