"""Choosing the OpenCL device: by name, never by list index.

With both PoCL builds installed (Debian's ``pocl-opencl-icd`` and PyPI's
``pocl-binary-distribution``) two platforms appear, in an order that depends
on the ICD loader; a list index would pick either.  ``select_device("skylake")``
takes the first device whose "platform: device" text contains the string
(case-insensitively); without a name the best CPU device is chosen, Debian's
PoCL first (it inlines OpenCL builtins; README.md gives the speed-up measured).
"""

from __future__ import annotations

import pyopencl as cl

__all__ = ["DeviceNotFound", "describe", "list_devices", "select_device"]


class DeviceNotFound(RuntimeError):
    pass


def _devices() -> list[tuple[cl.Platform, cl.Device]]:
    try:
        platforms = cl.get_platforms()
    except cl.Error:  # no ICD at all: pyopencl raises PLATFORM_NOT_FOUND_KHR
        return []
    out = []
    for platform in platforms:
        try:
            out.extend((platform, d) for d in platform.get_devices())
        except cl.Error:
            continue
    return out


def describe(device: cl.Device) -> dict:
    return {
        "platform": device.platform.name,
        "platform_version": device.platform.version,
        "name": device.name,
        "type": cl.device_type.to_string(device.type),
        "fp64": "cl_khr_fp64" in device.extensions,
        "compute_units": device.max_compute_units,
    }


def list_devices() -> list[dict]:
    """Every OpenCL device this process can see."""
    return [describe(d) for _, d in _devices()]


def _rank(platform: cl.Platform, device: cl.Device) -> tuple:
    is_cpu = bool(device.type & cl.device_type.CPU)
    # Debian's PoCL says "+debian" in its version; PyPI's build does not
    distro = "debian" in platform.version.lower()
    return (is_cpu, distro, "cl_khr_fp64" in device.extensions)


def select_device(name: str | None = None) -> cl.Device:
    """The device whose "platform: device" text contains ``name``, or the best CPU device."""
    found = _devices()
    if not found:
        raise DeviceNotFound(
            "no OpenCL device found: install PoCL (apt-get install pocl-opencl-icd, "
            "or pip install 'brass[pocl-pypi]')"
        )
    if name:
        key = name.lower()
        for platform, device in found:
            if key in f"{platform.name}: {device.name}".lower():
                return device
        seen = "; ".join(f"{p.name}: {d.name}" for p, d in found)
        raise DeviceNotFound(f"no OpenCL device matches {name!r}; devices: {seen}")
    return max(found, key=lambda pd: _rank(*pd))[1]
