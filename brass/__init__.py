"""Brass's public Python API: a facade over ``kernels``, ``jobs`` and ``service``.

::

    import brass

    scene = brass.load_scene("examples/spheres-floor.json", {"camera.width": 320})
    image, stats = brass.render(scene)                    # this machine's OpenCL device

    with brass.Client("http://127.0.0.1:8000") as client:  # a Brass server
        job = client.submit(scene).wait(timeout=60)
        png = job.image("png")

Every name is imported on first use (module ``__getattr__``), so ``import brass``
loads neither pyopencl, OpenImageIO, FastAPI, SQLAlchemy nor httpx.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

# name -> the submodule that defines it
_EXPORTS = {
    "load_scene": "brass.scene",
    "render": "brass.scene",
    "set_path": "brass.scene",
    "parse_value": "brass.scene",
    "Rendered": "brass.scene",
    "Scene": "brass.scene",
    "SceneError": "brass.scene",
    "Client": "brass.client",
    "Job": "brass.job",
    "JobPage": "brass.client",
    "BrassError": "brass.errors",
    "ApiError": "brass.errors",
    "SceneRejected": "brass.errors",
    "NotFound": "brass.errors",
    "Conflict": "brass.errors",
    "Unauthorized": "brass.errors",
    "ServerBusy": "brass.errors",
    "Unreachable": "brass.errors",
    "Unsupported": "brass.errors",
    "WaitTimeout": "brass.errors",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'brass' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # the next access skips __getattr__
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
