"""The geometry caches' byte budgets, importing nothing: :mod:`service.settings`
reads them here so that loading the settings does not load the cache's code
(:mod:`kernels.geocache`, with the BVH builder and the mesh instancing)."""

from __future__ import annotations

__all__ = ["DEFAULT_DEVICE_BYTES", "DEFAULT_HOST_BYTES"]

GiB = 1 << 30
DEFAULT_HOST_BYTES = 4 * GiB
"""A host's prepared-geometry cache on disk (``BRASS_GEOMETRY_CACHE_BYTES``)."""
DEFAULT_DEVICE_BYTES = 1 * GiB
"""Shapes a worker keeps uploaded to its device (``BRASS_DEVICE_GEOMETRY_BYTES``)."""
