"""``GET /v1/jobs/{id}/preview``: a small PNG of the frame a job is rendering, its
finished rows filled in and the rest transparent, for the dashboard's job page.

The workers write each task's finished rows into its ``preview`` column as they
render (:mod:`jobs.preview`); this route stacks those of one frame. A frame that
succeeded without a whole preview (it rendered faster than the workers'
``preview_seconds``) is shown from its stored image, scaled down the same way, when
it is no larger than ``max_convert_pixels``. The answer says which frame it shows
and how many of its preview rows are filled in the ``Brass-Preview-Frame`` and
``Brass-Preview-Rows`` headers (``rows/total``), and is never cached.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import Response

from jobs.models import JobStatus
from jobs.preview import compose, downscale, scale
from kernels.png import encode_png
from service.api.deps import ImagesDep, SettingsDep, StoreDep
from service.api.routes.frames import JobId, load_frames
from service.problems import Problem
from service.schemas import problem_responses

__all__ = ["router"]

router = APIRouter(prefix="/jobs", tags=["jobs"])

_S = JobStatus.SUCCEEDED.value


def _pick(frames, number: int | None):
    """The frame asked for; by default the first running one, else the first not
    yet succeeded, else the last."""
    if number is not None:
        found = next((f for f in frames if f.frame == number), None)
        if found is None:
            raise Problem(
                404, f"this job has no frame {number} (query.frame)",
                type="frame-not-found", title="Frame not found",
            )  # fmt: skip
        return found
    for wanted in (lambda f: f.status == JobStatus.RUNNING.value, lambda f: f.status != _S):
        found = next((f for f in frames if wanted(f)), None)
        if found is not None:
            return found
    return frames[-1]


def _from_image(images, settings, frame, size):
    """The succeeded frame's preview from its stored master, or None if it is gone
    or larger than ``max_convert_pixels``."""
    from kernels.image import read_image

    width, height = size
    if not frame.image_key or width * height > settings.max_convert_pixels:
        return None
    try:
        pixels, _ = read_image(images.get_bytes(frame.image_key, "exr"), "exr")
    except FileNotFoundError:
        return None
    return downscale(pixels)


@router.get(
    "/{job_id}/preview",
    response_class=Response,
    responses={
        200: {"description": "The frame's preview (RGBA PNG)", "content": {"image/png": {}}},
        **problem_responses(401, 404, 409, 422),
    },
)
def get_preview(
    job_id: JobId,
    settings: SettingsDep,
    store: StoreDep,
    images: ImagesDep,
    frame: Annotated[
        int | None,
        Query(description="the frame's number; default: the one rendering now"),
    ] = None,  # fmt: skip
):
    """A PNG of one frame as far as it has rendered (at most 512 pixels a side)."""
    job, frames = load_frames(store, job_id)
    if not frames:
        raise Problem(409, f"job {job_id} has no tasks to preview", type="preview-unavailable")
    chosen = _pick(frames, frame)
    camera = (job.scene or {}).get("camera")
    if camera is None:  # the scene of an old succeeded job is dropped: its image remains
        raise Problem(
            409, f"job {job_id} no longer keeps its scene: fetch its image instead",
            type="preview-unavailable", title="No preview",
        )  # fmt: skip
    size = (camera["width"], camera["height"])
    canvas, filled = compose(store.previews(job_id, chosen.frame), *size)
    if filled < canvas.shape[0] and chosen.status == _S:
        whole = _from_image(images, settings, chosen, size)
        if whole is not None:
            canvas, filled = whole, whole.shape[0]
    headers = {
        "Cache-Control": "no-store",
        "Brass-Preview-Rows": f"{filled}/{canvas.shape[0]}",
        "Brass-Preview-Scale": str(scale(*size)),
    }
    if chosen.frame is not None:
        headers["Brass-Preview-Frame"] = str(chosen.frame)
    return Response(encode_png(canvas), media_type="image/png", headers=headers)
