"""Route dependencies: the app's settings, job store and image store, and the token check."""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from jobs.assets import AssetStore, open_asset_store
from jobs.db_images import DatabaseImageStore
from jobs.images import ImageStore
from jobs.store import JobStore
from service.problems import Problem
from service.settings import Settings

__all__ = [
    "AssetsDep",
    "AuthDep",
    "ImagesDep",
    "SettingsDep",
    "StoreDep",
    "require_token",
    "token_matches",
]


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_store(request: Request) -> JobStore:
    return request.app.state.store


def get_images(request: Request) -> ImageStore | DatabaseImageStore:
    return request.app.state.images


def get_assets(request: Request) -> AssetStore:
    """The app's asset store, opened on first use beside its image store (the same
    database and data directory) unless ``create_app``'s caller set one."""
    state = request.app.state
    assets = getattr(state, "assets", None)
    if assets is None:
        assets = state.assets = open_asset_store(state.store, state.settings.data_dir)
    return assets


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[JobStore, Depends(get_store)]
ImagesDep = Annotated[ImageStore | DatabaseImageStore, Depends(get_images)]
AssetsDep = Annotated[AssetStore, Depends(get_assets)]

_bearer = HTTPBearer(
    auto_error=False,
    description="Needed on every /v1 call when the server has a token (BRASS_TOKEN).",
)


def _same(given: str, expected: str) -> bool:
    return secrets.compare_digest(given.encode(), expected.encode())


def token_matches(settings: Settings, authorization: str | None) -> bool:
    """Whether an ``Authorization`` header value carries the server's token (always
    true without one). For the middleware, which runs outside FastAPI's dependencies."""
    expected = settings.token_value
    if expected is None:
        return True
    scheme, _, given = (authorization or "").partition(" ")
    return scheme.lower() == "bearer" and _same(given.strip(), expected)


def require_token(
    settings: SettingsDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """With a token configured, refuse a request that does not carry it (401)."""
    expected = settings.token_value
    if expected is None:
        return
    if credentials is None:
        detail = "this server needs an API token: send 'Authorization: Bearer <token>'"
    elif not _same(credentials.credentials, expected):
        detail = "the bearer token is not valid for this server"
    else:
        return
    raise Problem(
        401, detail, type="unauthorized", headers={"WWW-Authenticate": 'Bearer realm="brass"'}
    )


AuthDep = Depends(require_token)
