"""``/healthz``: is the API up, is the job store reachable, is local storage writable,
is an OpenCL device usable."""

from __future__ import annotations

import threading

from fastapi import APIRouter
from fastapi.responses import JSONResponse

import service
from jobs.storage import storage_problem
from service.api.deps import ImagesDep, SettingsDep, StoreDep
from service.schemas import HealthOut

router = APIRouter(tags=["health"])

_lock = threading.Lock()
_devices: list[dict] | None = None
_device_error: str | None = None


def opencl_devices() -> tuple[list[dict], str | None]:
    """``kernels.device.list_devices()``, asked once per process (it is slow-ish and fixed)."""
    global _devices, _device_error
    with _lock:
        if _devices is None:
            try:
                from kernels.device import list_devices

                _devices = list_devices()
            except Exception as exc:  # no pyopencl, no ICD loader, a broken driver
                _devices, _device_error = [], f"{type(exc).__name__}: {exc}"
        return _devices, _device_error


def opencl_status(device: str | None) -> dict:
    devices, error = opencl_devices()
    if device:
        key = device.lower()
        matching = [d for d in devices if key in f"{d['platform']}: {d['name']}".lower()]
    else:
        matching = devices
    status = {"usable": bool(matching), "devices": devices, "device_setting": device}
    if error:
        status["error"] = error
    elif not devices:
        status["error"] = "no OpenCL device found (install PoCL: apt-get install pocl-opencl-icd)"
    elif not matching:
        status["error"] = f"no OpenCL device matches BRASS_DEVICE={device!r}"
    return status


def storage_dirs(data_dir, images) -> list:
    """The directories this process and its local workers write to: the data
    directory (the SQLite file), and the image files or this host's image cache."""
    root = getattr(images, "root", None)
    if root is None:
        root = images.cache.root  # DatabaseImageStore: conversions cached here
    return [data_dir, root]


@router.get("/healthz", response_model=HealthOut, responses={503: {"model": HealthOut}})
def healthz(settings: SettingsDep, store: StoreDep, images: ImagesDep):
    """Liveness and readiness: job store, queue depth, storage and OpenCL device."""
    body = {"status": "ok", "version": service.__version__}
    try:
        body["queue_depth"] = store.queue_depth()
        body["database"] = "ok"
    except Exception as exc:
        body["status"] = "error"
        body["database"] = f"{type(exc).__name__}: {exc}"
    problem = storage_problem(storage_dirs(settings.data_dir, images))
    body["storage"] = problem or "ok"
    if problem is not None:
        body["status"] = "error"
    body["opencl"] = opencl_status(settings.device)
    return JSONResponse(body, status_code=200 if body["status"] == "ok" else 503)
