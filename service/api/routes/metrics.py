"""``/metrics``: Prometheus text exposition, written by ``prometheus_client``."""

from __future__ import annotations

import threading

from fastapi import APIRouter, Request
from fastapi.responses import Response
from prometheus_client import CollectorRegistry

import service
from service.api.deps import SettingsDep, StoreDep
from service.api.routes.health import opencl_status
from service.metrics import StoreCollector, exposition, metrics_registry

router = APIRouter(tags=["metrics"])

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
_lock = threading.Lock()


def _registry(request: Request, settings, store) -> CollectorRegistry:
    """The app's registry, made at its first scrape (one per app, not the global one)."""
    state = request.app.state
    with _lock:
        if getattr(state, "metrics_registry", None) is None:
            collector = StoreCollector(
                store,
                state.render_totals,
                lambda: opencl_status(settings.device)["usable"],
                service.__version__,
            )
            state.metrics_registry = metrics_registry(collector)
        return state.metrics_registry


@router.get(
    "/metrics",
    response_class=Response,
    responses={200: {"description": "Prometheus text format", "content": {CONTENT_TYPE: {}}}},
)
def metrics(request: Request, settings: SettingsDep, store: StoreDep):
    """Queue depth, jobs by state, render seconds and rays per second."""
    return Response(exposition(_registry(request, settings, store)), media_type=CONTENT_TYPE)
