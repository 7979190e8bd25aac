"""``/v1/assets``: upload a mesh file, stored by its sha256; ask whether one exists.

The body is streamed into the asset store (``jobs.assets``) while it arrives, so
an upload never sits in memory whole, and refused with 413 past ``max_asset_bytes``.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Iterator
from typing import Annotated

import anyio.from_thread
from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import Response
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from jobs.assets import AssetInfo, AssetTooLarge, BadAsset, asset_hex
from kernels.meshio import FORMATS
from kernels.scene import FieldError
from service.api.deps import AssetsDep, SettingsDep
from service.problems import Problem, body_too_large
from service.schemas import problem_responses

__all__ = ["AssetOut", "router"]

router = APIRouter(prefix="/assets", tags=["assets"])

# api.md's media types; application/octet-stream takes ?format= (or is sniffed).
MEDIA_FORMATS = {
    "model/ply": "ply",
    "model/obj": "obj",
    "model/gltf-binary": "glb",
    "model/gltf+json": "gltf",
}
OCTET = "application/octet-stream"

AssetId = Annotated[
    str,
    Path(
        description="the asset's id: 'sha256:' and 64 lowercase hex digits, as POST "
        "/v1/assets returns",
        json_schema_extra={"pattern": "^sha256:[0-9a-f]{64}$"},
    ),
]


class AssetOut(BaseModel):
    """A stored mesh file, as shared/spec/api.md (Revision 2) shows it."""

    id: str = Field(description="'sha256:' and the hex digest of the file's bytes")
    format: str = Field(description="ply, obj, glb or gltf, as the bytes were read")
    size: int = Field(description="the file's size in bytes")
    triangles: int
    vertices: int
    bounds: list[list[float]] = Field(description="[[min x, y, z], [max x, y, z]]")
    normals: bool = Field(description="whether the file carries vertex normals")

    @classmethod
    def of(cls, info: AssetInfo) -> AssetOut:
        return cls(**info.describe())


def _format(content_type: str | None, format: str | None) -> str | None:
    """The declared format, from the media type or (for octet-stream) ``?format``."""
    media = (content_type or "").split(";", 1)[0].strip().lower()
    if media in MEDIA_FORMATS:
        declared = MEDIA_FORMATS[media]
        if format is not None and format.lower() != declared:
            raise Problem(
                422,
                f"query.format: {format!r} contradicts the Content-Type {media} ({declared})",
                type="invalid-request",
                title="Invalid request parameters",
                errors=[FieldError("query.format", f"must be {declared} or left out")],
            )
        return declared
    if media == OCTET:
        return format
    raise Problem(
        415,
        f"send the mesh file with Content-Type {', '.join(MEDIA_FORMATS)}, or {OCTET} "
        f"with ?format={'|'.join(FORMATS)}",
        type="unsupported-media-type",
    )


def _too_large(limit: int) -> Problem:
    return body_too_large("the asset", limit, "max_asset_bytes")


def _chunks(stream: AsyncIterator[bytes]) -> Iterator[bytes]:
    """The request body's chunks, for a store running in a worker thread: each is
    awaited on the event loop (precondition: called from ``run_in_threadpool``)."""
    iterator = stream.__aiter__()

    async def next_chunk():
        try:
            return await iterator.__anext__()
        except StopAsyncIteration:
            return None

    while (chunk := anyio.from_thread.run(next_chunk)) is not None:
        if chunk:
            yield chunk


@router.post(
    "",
    status_code=201,
    response_model=AssetOut,
    responses={
        200: {"model": AssetOut, "description": "The same bytes were stored already"},
        **problem_responses(401, 413, 415, 422),
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "description": "A mesh file (PLY, OBJ, glTF 2.0 or GLB), self-contained.",
            "content": {m: {} for m in (*MEDIA_FORMATS, OCTET)},
        }
    },
)
async def upload_asset(
    request: Request,
    response: Response,
    settings: SettingsDep,
    assets: AssetsDep,
    format: Annotated[
        str | None,
        Query(
            description="with application/octet-stream: ply, obj, glb or gltf "
            "(default: sniffed from the bytes)",
            json_schema_extra={"enum": list(FORMATS)},
            max_length=8,
        ),
    ] = None,
):
    """Store a mesh file by content: 201 (Location: the asset), 200 if already stored."""
    declared = _format(request.headers.get("content-type"), format)
    limit = settings.max_asset_bytes
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > limit:
        raise _too_large(limit)
    try:
        info = await run_in_threadpool(
            assets.put_stream, _chunks(request.stream()), limit, declared
        )
    except AssetTooLarge:
        raise _too_large(limit) from None
    except BadAsset as exc:
        raise Problem(
            422,
            f"body: {exc}",
            type="invalid-asset",
            title="Not a mesh file this server reads",
            errors=[FieldError("body", str(exc))],
        ) from None
    response.status_code = 201 if info.created else 200
    response.headers["Location"] = str(request.app.url_path_for("get_asset", asset_id=info.id))
    return AssetOut.of(info)


def _not_found(asset_id: str) -> Problem:
    return Problem(
        404,
        f"no asset with id {asset_id!r}: upload the file first (POST /v1/assets)",
        type="asset-not-found",
        title="Asset not found",
    )


def _info(assets, asset_id: str) -> AssetInfo:
    try:
        asset_hex(asset_id)
    except ValueError:
        raise _not_found(asset_id) from None
    info = assets.info(asset_id)
    if info is None:
        raise _not_found(asset_id)
    return info


@router.get("/{asset_id}", response_model=AssetOut, responses=problem_responses(401, 404, 422))
def get_asset(asset_id: AssetId, assets: AssetsDep):
    """An asset's description (404 if no such asset is stored)."""
    return AssetOut.of(_info(assets, asset_id))


@router.head("/{asset_id}", response_class=Response, responses=problem_responses(401, 404, 422))
def head_asset(asset_id: AssetId, assets: AssetsDep):
    """Whether an asset is stored: 200 or 404, no body."""
    _info(assets, asset_id)
    return Response(status_code=200)
