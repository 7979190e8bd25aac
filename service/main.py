"""The FastAPI application: ``create_app(settings)``."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator
from functools import partial

from fastapi import APIRouter, FastAPI, Request
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.openapi.utils import get_openapi
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool

import service
from jobs.db_images import DatabaseImageStore
from jobs.housekeeping import sweep_images
from jobs.images import ImageStore, open_image_store
from jobs.store import JobStore
from kernels.scene import Scene
from service import guards
from service.api.deps import AuthDep
from service.api.routes import (
    assets,
    dashboard,
    events,
    farm,
    frames,
    health,
    jobs,
    metrics,
    preview,
    workers,
)  # fmt: skip
from service.metrics import RenderTotals
from service.problems import install_handlers
from service.schemas import ProblemOut, problem_responses
from service.settings import Settings

__all__ = ["create_app"]

log = logging.getLogger("brass.service")

DESCRIPTION = """\
Brass renders scene documents (a Phong ray tracer in OpenCL) in the background.
POST a scene to `/v1/jobs`, follow the job at its `Location`, fetch its image from
`/v1/jobs/{id}/image`. Errors are `application/problem+json` (RFC 9457).
"""

# The docs pages may load from this server only. ReDoc's sidebar asks for its maker's
# logo from a CDN whatever its options: the policy keeps the browser from sending that.
# Swagger UI starts from an inline script; both inline their styles and use data: images.
DOCS_POLICY = (
    "default-src 'none'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; font-src 'self' data:; connect-src 'self'; worker-src 'self' blob:; "
    "base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)


async def _expiry_loop(app: FastAPI) -> None:
    settings: Settings = app.state.settings
    while True:
        try:
            deleted = await run_in_threadpool(
                lambda: sweep_images(
                    app.state.store,
                    app.state.images,
                    settings.image_ttl_seconds,
                    job_retention_seconds=settings.job_retention_seconds,
                    scene_retention_seconds=settings.scene_retention_seconds,
                )
            )
            if deleted:
                log.info("deleted %d expired or orphaned image(s)", deleted)
            await run_in_threadpool(app.state.store.forget_workers, settings.image_ttl_seconds)
        except Exception:  # keep expiring next time; a failure here must not stop the API
            log.exception("image expiry failed")
        await asyncio.sleep(settings.expiry_interval_seconds)


@contextlib.asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    task = asyncio.create_task(_expiry_loop(app), name="brass-image-expiry")
    events_task = asyncio.create_task(events.expiry_loop(app), name="brass-event-expiry")
    try:
        with events.start_background(app):  # SSE wake-ups, webhook delivery
            yield
    finally:
        for t in (task, events_task):
            t.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await t


def _answers(doc: dict, token: bool) -> None:
    """Every operation may answer 422 (guards.KnownQuery refuses a query parameter it
    does not declare); without a token nothing asks for one: no bearer scheme, no 401."""
    if not token:
        doc.get("components", {}).pop("securitySchemes", None)
    for operations in doc["paths"].values():
        for operation in operations.values():
            responses = operation.setdefault("responses", {})
            responses.setdefault("422", problem_responses(422)[422])
            if not token:
                operation.pop("security", None)
                responses.pop("401", None)


def _openapi(app: FastAPI):
    """FastAPI's document plus the scene document's schema and the problem shape; the
    bearer token only where the server has one."""

    def build() -> dict:
        if app.openapi_schema:
            return app.openapi_schema
        doc = get_openapi(
            title=app.title, version=app.version, description=app.description, routes=app.routes
        )
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        for model, name in ((Scene, "Scene"), (ProblemOut, "Problem")):
            schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
            schemas.update(schema.pop("$defs", {}))
            schemas[name] = schema
        _answers(doc, token=app.state.settings.token_value is not None)
        app.openapi_schema = doc
        return doc

    return build


def _docs_pages(app: FastAPI) -> None:
    """/docs (Swagger UI) and /redoc (ReDoc) with their scripts, style sheet and icon
    from fastapi-offline's copies under ``guards.DOCS_STATIC``, not from a CDN: farms
    run offline. Relative to the request's root path (behind a proxy's prefix)."""
    static = guards.DOCS_STATIC
    app.mount(static, StaticFiles(packages=[("fastapi_offline", "static")]), name="docs-static")
    redirect = "/docs/oauth2-redirect"

    def page(request: Request, render, title: str, **urls: str) -> HTMLResponse:
        """``render``'s page of the OpenAPI document with ``urls`` under the root path,
        and the policy."""
        root = request.scope.get("root_path", "")
        local = {name: f"{root}{url}" for name, url in urls.items()}
        openapi_url = f"{root}{app.openapi_url}"
        response = render(title=f"{app.title} - {title}", openapi_url=openapi_url, **local)
        response.headers["Content-Security-Policy"] = DOCS_POLICY
        return response

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        return page(
            request,
            get_swagger_ui_html,
            "Swagger UI",
            swagger_js_url=f"{static}/swagger-ui-bundle.js",
            swagger_css_url=f"{static}/swagger-ui.css",
            swagger_favicon_url=f"{static}/favicon.png",
            oauth2_redirect_url=redirect,
        )

    @app.get(redirect, include_in_schema=False)
    async def swagger_ui_redirect() -> HTMLResponse:
        response = get_swagger_ui_oauth2_redirect_html()
        response.headers["Content-Security-Policy"] = DOCS_POLICY
        return response

    @app.get("/redoc", include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        return page(
            request,
            partial(get_redoc_html, with_google_fonts=False),
            "ReDoc",
            redoc_js_url=f"{static}/redoc.standalone.js",
            redoc_favicon_url=f"{static}/favicon.png",
        )


def create_app(
    settings: Settings | None = None,
    *,
    store: JobStore | None = None,
    images: ImageStore | DatabaseImageStore | None = None,
) -> FastAPI:
    """The API over ``settings``' job store and its images: files in the data
    directory (created if need be) for SQLite, the database for PostgreSQL."""
    settings = settings or Settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    app = FastAPI(
        title="Brass",
        version=service.__version__,
        description=DESCRIPTION,
        lifespan=_lifespan,
        docs_url=None,  # _docs_pages: served from local copies
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.store = store or JobStore(settings.database)
    app.state.images = images or open_image_store(app.state.store, settings.data_dir)
    app.state.render_totals = RenderTotals()

    install_handlers(app)
    guards.install(app, settings)
    v1 = APIRouter(prefix="/v1", dependencies=[AuthDep])
    v1.include_router(jobs.router)
    v1.include_router(farm.router)
    v1.include_router(frames.router)
    v1.include_router(preview.router)
    v1.include_router(workers.router)
    v1.include_router(assets.router)
    v1.include_router(dashboard.stats)
    v1.include_router(events.router)
    app.include_router(v1)
    app.include_router(health.router)
    app.include_router(metrics.router)
    _docs_pages(app)
    app.include_router(dashboard.pages)
    app.openapi = _openapi(app)
    return app
