"""``/metrics``: Prometheus text exposition."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse

import service
from service.api.deps import SettingsDep, StoreDep
from service.api.routes.health import opencl_status
from service.metrics import RenderTotals, exposition

router = APIRouter(tags=["metrics"])

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


@router.get("/metrics", response_class=PlainTextResponse)
def metrics(request: Request, settings: SettingsDep, store: StoreDep):
    """Queue depth, jobs by state, render seconds and rays per second."""
    totals: RenderTotals = request.app.state.render_totals
    totals.update(store)
    text = exposition(
        queue_depth=store.queue_depth(),
        counts=store.counts(),
        totals=totals,
        opencl_usable=opencl_status(settings.device)["usable"],
        version=service.__version__,
    )
    return PlainTextResponse(text, media_type=CONTENT_TYPE)
