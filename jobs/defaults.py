"""Defaults of the job store's housekeeping and of image conversion, importing nothing.

``service.settings`` takes these as its defaults (it is their single reader there),
and :mod:`jobs.housekeeping` and :mod:`jobs.images` re-export them; kept apart from
those modules so that reading the settings does not load SQLAlchemy.
"""

__all__ = ["JOB_RETENTION_SECONDS", "MAX_CONVERT_PIXELS", "SCENE_RETENTION_SECONDS"]

JOB_RETENTION_SECONDS = 30 * 86400.0
"""Finished jobs are kept this long by default (then 404)."""
SCENE_RETENTION_SECONDS = 7 * 86400.0
"""Succeeded jobs' scene documents are kept this long by default (the image TTL's
default: after it neither the image nor the scene is kept)."""

MAX_CONVERT_PIXELS = 4096 * 4096
"""The most pixels :meth:`jobs.images.ImageStore.get_bytes` converts on demand (see
the module docstring of :mod:`jobs.images` and ``docs/service.md`` for the memory
this takes)."""
