"""Is local storage writable? The probe behind ``/healthz`` and a worker's health.

A read-only, full or missing data directory is a fault of the host, not of a job:
a worker that cannot store an image hands its job back with a back-off (no attempt
burnt, see :meth:`jobs.store.JobStore.defer`), reports itself unhealthy in the
registry, and probes again before it claims more work; ``/healthz`` answers 503
with the reason.

The probe writes and removes a small hidden file in each directory (through
:func:`kernels.files.atomic_write`, not durable: it proves the directory takes new
files, which is what an image write needs) and checks the free space.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable
from pathlib import Path

from kernels.files import atomic_write

__all__ = ["MIN_FREE_BYTES", "image_dirs", "is_storage_error", "storage_problem"]

MIN_FREE_BYTES = 64 << 20
"""Below this much free space a directory counts as full (a float master of a
1920×1080 image is about 25 MB)."""

_PROBE = ".brass-write-probe"


def storage_problem(directories: Iterable[str | os.PathLike], need_bytes: int = 0) -> str | None:
    """None if every directory takes a new file and has ``max(need_bytes,
    MIN_FREE_BYTES)`` free; else what is wrong, naming the directory."""
    need = max(int(need_bytes), MIN_FREE_BYTES)
    for directory in directories:
        path = Path(directory)
        probe = path / _PROBE
        try:
            atomic_write(probe, b"probe\n", durable=False)
            probe.unlink()
            stat = os.statvfs(path)
        except OSError as exc:
            with contextlib.suppress(OSError):
                probe.unlink()
            return f"{path} is not writable: {exc.strerror or exc}"
        free = stat.f_bavail * stat.f_frsize
        if free < need:
            return f"{path} is full: {free >> 20} MiB free, {need >> 20} MiB needed"
    return None


def image_dirs(images) -> list[Path]:
    """The local directories an image store writes masters to: an
    :class:`jobs.images.ImageStore`'s root; none for a
    :class:`jobs.db_images.DatabaseImageStore` (masters go to the database)."""
    root = getattr(images, "root", None)
    return [Path(root)] if root is not None else []


def is_storage_error(exc: BaseException, directories: Iterable[str | os.PathLike]) -> str | None:
    """Was ``exc`` (raised by an image store's ``put``) a storage fault? The reason if
    so: an ``OSError`` always is; anything else (OpenImageIO reports a file it cannot
    open as a ``ValueError``) is one when the directories fail the probe now."""
    problem = storage_problem(directories)
    if problem is not None:
        return problem
    if isinstance(exc, OSError):
        return f"cannot store the image: {exc}"
    return None
