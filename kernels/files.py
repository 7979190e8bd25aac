"""Atomic file writes: the one place that knows how a file appears whole or not at all.

A file is written under a hidden temporary name in its destination's directory
(so the final rename or link is atomic on POSIX file systems), fsynced, then
moved into place; on any failure the temporary file is removed. ``once=True``
links instead of renaming, so an existing destination is never replaced
(``FileExistsError``): the write-once rule of the image stores.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Callable


def fsync_dir(path: str | os.PathLike) -> None:
    """Make a directory's entries (a rename, a link, a new file) durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_file(path: str | os.PathLike) -> None:
    """Make a file's contents durable (its name needs :func:`fsync_dir` too)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(
    path: str | os.PathLike,
    write: Callable[[str], None] | bytes,
    *,
    once: bool = False,
    durable: bool = True,
    suffix: str = "",
) -> None:
    """Create ``path`` whole or not at all.

    ``write`` is the file's bytes, or a function that writes the file at the
    temporary path it is given (an encoder that wants a file name). ``suffix``
    ends the temporary name (some encoders pick the format by extension).
    ``durable`` fsyncs the file and its directory, so the file survives a crash
    once this returns. ``once`` refuses to replace an existing file
    (``FileExistsError``).
    """
    path = os.fspath(path)
    directory, name = os.path.split(os.path.abspath(path))
    tmp = os.path.join(directory, f".{name}.{uuid.uuid4().hex}.tmp{suffix}")
    try:
        if isinstance(write, bytes | bytearray | memoryview):
            with open(tmp, "xb") as f:
                f.write(write)
        else:
            write(tmp)
        if durable:
            fsync_file(tmp)
        if once:
            os.link(tmp, path)
        else:
            os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
    if durable:
        fsync_dir(directory)
