"""``/v1/jobs/{id}/frames``: the frames of a job, one frame's image, and the archive
or video of them all that ``GET /v1/jobs/{id}/image`` answers for a many-frame job.

Each frame is a task (:mod:`jobs.tasks`) with its own image in the image store. The
archive (zip or tar) is built in a temporary file the server names, entries named
``frame_0001.png`` by frame number, and refused with 413 once it would pass
``max_archive_bytes``. ``?format=mp4`` or ``webm`` encodes the frames with ffmpeg
(the ``ffmpeg`` setting: Debian's ``ffmpeg`` package), from PNGs written to a
temporary directory the server names, under ``video_timeout_seconds``; without
ffmpeg the answer is 501 naming the package and the setting.
"""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import tarfile
import tempfile
import zipfile
from pathlib import Path as FilePath
from typing import Annotated

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import Response
from starlette.background import BackgroundTask
from starlette.responses import FileResponse

from jobs.images import ImageTooLarge
from jobs.models import JobNotFound, JobStatus
from kernels.formats import FORMATS, normalize_format
from kernels.scene import FieldError
from service.api.deps import ImagesDep, SettingsDep, StoreDep
from service.problems import Problem, job_not_found, scrub_paths
from service.schemas import FrameLinks, FrameList, FrameOut, problem_responses

__all__ = ["ARCHIVES", "VIDEOS", "JobId", "frames_answer", "load_frames", "router", "stored_bytes"]

router = APIRouter(prefix="/jobs", tags=["jobs"])

ARCHIVES = {"zip": "application/zip", "tar": "application/x-tar"}
VIDEOS = {"mp4": ("video/mp4", ["-c:v", "libx264", "-pix_fmt", "yuv420p"]),
          "webm": ("video/webm", ["-c:v", "libvpx-vp9", "-b:v", "0", "-crf", "32"])}  # fmt: skip
JobId = Annotated[
    str,
    Path(description="the job's id", json_schema_extra={"pattern": "^[0-9a-f]{32}$"}),
]
FrameNumber = Annotated[
    int, Path(description="the frame's number, from frames.start to frames.end (not an index)")
]


def load_frames(store, job_id: str):
    """The job and its frames; 404 if there is no such job."""
    try:
        return store.get(job_id), store.frames(job_id)
    except JobNotFound:
        raise job_not_found(job_id) from None


def _out(paths, job_id: str, f) -> FrameOut:
    image = None
    if f.status == JobStatus.SUCCEEDED.value:
        image = (
            paths.url_path_for("get_frame_image", job_id=job_id, frame=str(f.frame))
            if f.frame is not None
            else paths.url_path_for("get_image", job_id=job_id)
        )
    return FrameOut(
        frame=f.frame,
        status=f.status,
        progress=f.progress,
        attempts=f.attempts,
        error=scrub_paths(f.error) if f.error else None,
        stats=f.stats,
        links=FrameLinks(image=None if image is None else str(image)),
    )


@router.get(
    "/{job_id}/frames",
    response_model=FrameList,
    response_model_exclude_unset=True,
    responses=problem_responses(401, 404, 422),
)
def list_frames(request: Request, job_id: JobId, store: StoreDep):
    """The job's frames in order, each with its status (a still job: one, frame null)."""
    _, frames = load_frames(store, job_id)
    return FrameList(job=job_id, frames=[_out(request.app, job_id, f) for f in frames])


def _bad_format(message: str) -> Problem:
    return Problem(
        422,
        f"format: {message}",
        type="invalid-request",
        title="Invalid request parameters",
        errors=[FieldError("query.format", message)],
    )


def _frame_bytes(images, settings, job_id: str, f, fmt: str) -> bytes:
    """One stored frame as ``fmt``; 409 before it succeeded, 410 once deleted, 422 if
    too large to convert."""
    if f.status != JobStatus.SUCCEEDED.value or not f.image_key:
        raise Problem(
            409,
            f"frame {f.frame} of job {job_id} is {f.status}: its image exists once it has "
            "succeeded",
            type="image-not-ready",
            title="No image yet",
        )
    expired = Problem(
        410, f"frame {f.frame} of job {job_id} has expired", type="image-expired",
        title="Image expired",
    )  # fmt: skip
    return stored_bytes(images, settings, f.image_key, fmt, expired)


def stored_bytes(images, settings, key: str, fmt: str, expired: Problem) -> bytes:
    """A stored image as ``fmt``: ``expired`` (a 410) once it is gone, 422 if too large
    to convert (the server's ``max_convert_pixels``)."""
    try:
        return images.get_bytes(key, fmt, max_pixels=settings.max_convert_pixels)
    except FileNotFoundError:
        raise expired from None
    except ImageTooLarge as exc:
        raise Problem(
            422, f"query.format: {exc} (the server's max_convert_pixels)",
            type="conversion-too-large", title="Image too large to convert",
        ) from None  # fmt: skip


@router.get(
    "/{job_id}/frames/{frame}/image",
    response_class=Response,
    responses={
        200: {
            "description": "The frame's image, in the format asked for",
            "content": {f.content_type: {} for f in FORMATS.values()},
        },
        **problem_responses(401, 404, 409, 410, 422),
    },
)
def get_frame_image(
    job_id: JobId,
    frame: FrameNumber,
    settings: SettingsDep,
    store: StoreDep,
    images: ImagesDep,
    format: Annotated[
        str | None,
        Query(
            description="png, exr, tiff or jpg; default: the scene's output.format", max_length=16
        ),
    ] = None,  # fmt: skip
):
    """One frame's image, by its number (409 until that frame has succeeded)."""
    job, frames = load_frames(store, job_id)
    found = next((f for f in frames if f.frame == frame), None)
    if found is None:
        numbers = [f.frame for f in frames if f.frame is not None]
        which = f"{numbers[0]}..{numbers[-1]}" if numbers else "none: it is a still"
        raise Problem(
            404, f"job {job_id} has no frame {frame} (its frames: {which})",
            type="frame-not-found", title="Frame not found",
        )  # fmt: skip
    try:
        fmt = normalize_format(format or job.output_format)
    except ValueError as exc:
        raise _bad_format(str(exc)) from None
    info = FORMATS[fmt]
    data = _frame_bytes(images, settings, job_id, found, fmt)
    name = f"{job_id}-frame_{frame:04d}{info.extension}"
    return Response(
        data,
        media_type=info.content_type,
        headers={"Content-Disposition": f'inline; filename="{name}"'},
    )


def frames_answer(job, frames, images, settings, format: str | None, archive: str | None):
    """``GET /v1/jobs/{id}/image`` of a many-frame job: every frame in an archive
    (``archive`` zip, the default, or tar; each frame as ``format``, default the
    scene's), or the sequence as a video when ``format`` is mp4 or webm."""
    if format in VIDEOS:
        return _video(job, frames, images, settings, format)
    try:
        fmt = normalize_format(format or job.output_format)
    except ValueError as exc:
        raise _bad_format(f"{exc}; or mp4, webm for a video of the frames") from None
    kind = archive or "zip"
    fd, name = tempfile.mkstemp(prefix="brass-frames-", suffix=f".{kind}")
    os.close(fd)
    path = FilePath(name)
    try:
        _write_archive(path, kind, job, frames, images, settings, fmt)
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return FileResponse(
        path,
        media_type=ARCHIVES[kind],
        filename=f"{job.id}-frames.{kind}",
        background=BackgroundTask(path.unlink, missing_ok=True),
    )


def _too_large(what: str, settings) -> Problem:
    return Problem(
        413,
        f"the {what} would pass {settings.max_archive_bytes} bytes (the server's "
        "max_archive_bytes): fetch the frames one by one from /frames/{n}/image",
        type="archive-too-large",
        title="Archive too large",
    )


def _open_archive(path, kind: str):
    if kind == "zip":
        return zipfile.ZipFile(path, "w", zipfile.ZIP_STORED)  # PNG/EXR: compressed already
    return tarfile.open(path, "w")


def _write_archive(path, kind, job, frames, images, settings, fmt) -> None:
    """Write the frames into ``path`` (zip or tar), 413 past ``max_archive_bytes``."""
    ext, total = FORMATS[fmt].extension, 0
    with _open_archive(path, kind) as out:
        for f in frames:
            data = _frame_bytes(images, settings, job.id, f, fmt)
            total += len(data)
            if total > settings.max_archive_bytes:
                raise _too_large("archive", settings)
            name = f"frame_{f.frame:04d}{ext}"  # numbers from the store, never user text
            if kind == "zip":
                out.writestr(name, data)
            else:
                entry = tarfile.TarInfo(name)
                entry.size = len(data)
                out.addfile(entry, io.BytesIO(data))


def _video(job, frames, images, settings, format: str) -> Response:
    """The frames as an mp4/webm made by ffmpeg (501 without it, 503 past its time)."""
    ffmpeg = shutil.which(settings.ffmpeg)
    if ffmpeg is None:
        raise Problem(
            501,
            f"?format={format} needs ffmpeg, which this server does not have: install "
            f"Debian's ffmpeg package (apt-get install ffmpeg) or point the ffmpeg setting "
            f"(BRASS_FFMPEG) at one; the frames are served as an archive without it",
            type="video-unavailable",
            title="No video encoder",
        )
    media, codec = VIDEOS[format]
    with tempfile.TemporaryDirectory(prefix="brass-video-") as tmp:
        folder, total = FilePath(tmp), 0
        for i, f in enumerate(frames):
            data = _frame_bytes(images, settings, job.id, f, "png")
            total += len(data)
            if total > settings.max_archive_bytes:
                raise _too_large("video's frames", settings)
            (folder / f"frame_{i:06d}.png").write_bytes(data)
        out = folder / f"video.{format}"
        command = [ffmpeg, "-nostdin", "-loglevel", "error", "-framerate", str(settings.video_fps),
                   "-i", str(folder / "frame_%06d.png"), *codec, str(out)]  # fmt: skip
        try:
            done = subprocess.run(
                command, capture_output=True, timeout=settings.video_timeout_seconds
            )
        except subprocess.TimeoutExpired:
            raise Problem(
                503, f"ffmpeg took longer than {settings.video_timeout_seconds} s (the "
                "server's video_timeout_seconds)", type="video-timeout", title="Video timeout",
            ) from None  # fmt: skip
        if done.returncode != 0 or not out.is_file():
            message = scrub_paths(done.stderr.decode(errors="replace")[-500:])
            raise Problem(500, f"ffmpeg failed: {message}", type="video-failed")
        data = out.read_bytes()
    name = f"{job.id}.{format}"
    return Response(
        data, media_type=media, headers={"Content-Disposition": f'inline; filename="{name}"'}
    )
