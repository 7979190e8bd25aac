"""Building the OpenCL programs: one module, one cache.

The kernel is one real ``.cl`` file, ``kernels/cl/trace.cl``, with its
headers beside it (as pyopencl keeps ``pyopencl/cl/``), plus ``params.h``,
generated from the parameter tables of :mod:`kernels.abi`.  A program is
specialised per scene at build time: a :class:`Features` value becomes
``-D`` build options made only from validated integers (and the constants of
:mod:`kernels.abi`), so the code for what a scene lacks is compiled out and
no scene text ever reaches the compiler.  Every variant builds the same
integrator: 16 (fp32) or 8 (fp64) lanes walking BVHs, or, for ``plain``,
one lane testing every primitive.

Where a program comes from (``build_program``'s second value, a job's
``stats.program``), first found first:

* ``"memory"``: built or loaded before on this context, in this process.
* ``"disk"``: this host's binary of it (``clGetProgramInfo(CL_PROGRAM_BINARIES)``)
  under :func:`binary_cache_dir`, next to PoCL's own cache.
* ``"store"``: a binary another process (on any host with the same device and driver)
  stored in the :class:`BinaryStore` given to :func:`use_binary_store` (the job store's
  ``program_binaries``, :mod:`jobs.binaries`).
* ``"built"``: compiled from source, then saved to the two above.

A binary is keyed by :class:`ProgramKey` (device, driver, the source's hash, the
build options) and carries its sha256, checked before it is loaded; one that does
not match, or that the driver refuses, is dropped and the next place is tried.

PoCL specialises a kernel's work-group function for each local size (and whether
the global offset is zero) at its first launch, 0.2-0.3 s each; the generic
function, compiled with the program, is part of the binary. Importing this module
turns the specialisation off (``POCL_WORK_GROUP_SPECIALIZATION=0`` unless set): the
local size is fixed anyway, the speed measured the same (docs/benchmarks.md,
"Latency"), and a program loaded from a binary then launches without compiling.

Programs are built with ``-w``, the one warning option OpenCL defines: PoCL on a CPU
without AVX-512 warns, for each function of the 16-lane packets, that a ``float16``
argument "changes the ABI" (about 190 lines and "N warnings generated." on stderr a
build; the code is correct, each vector in two AVX2 registers, and 16 lanes measured
faster there than 8 on spheres). pyopencl would also turn any log of a build that
succeeded into a ``CompilerWarning`` on stderr; this module ignores that warning
and writes such a log to its ``brass.program`` logger at debug level. A failed build
still raises, with its log.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import threading
import warnings
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Protocol
from weakref import WeakKeyDictionary

# Read by PoCL when it compiles, so it must be set before the first build.
os.environ.setdefault("POCL_WORK_GROUP_SPECIALIZATION", "0")

import pyopencl as cl  # noqa: E402

# A successful build's log goes to the debug log (_compile), not to stderr.
warnings.filterwarnings("ignore", category=cl.CompilerWarning)

from kernels import abi  # noqa: E402
from kernels.files import atomic_write  # noqa: E402

__all__ = [
    "ORIGINS",
    "BinaryStore",
    "Features",
    "ProgramKey",
    "binary_cache_dir",
    "build_program",
    "kernel_source",
    "use_binary_store",
]

log = logging.getLogger("brass.program")

ORIGINS = ("memory", "disk", "store", "built")


@dataclass(frozen=True)
class Features:
    """What a scene needs of the kernel; every field is a small validated integer.

    The defaults are the generic kernel: every object kind compiled in, and
    ``shadows``, ``max_depth`` and ``spp_k`` left as ``None``, which makes
    them kernel arguments instead of constants.
    """

    spheres: bool = True
    planes: bool = True
    triangles: bool = True
    ellipsoids: bool = True  # spheres under a transform
    normals: bool = True  # vertex normals on some triangles
    instances: bool = True  # meshes sharing a shape (kernels/instancing.py)
    shadows: bool | None = None
    max_depth: int | None = None
    spp_k: int | None = None
    many_lights: bool = True
    fp64: bool = False
    robust: bool = True
    packet: bool = True  # packets and BVHs; False: one lane per pixel, brute force ("plain")
    pixel_list: bool = False  # also build render_pixels (kernels/error_estimate.py)

    def __post_init__(self):
        if self.max_depth is not None and not 0 <= self.max_depth <= 16:
            raise ValueError(f"max_depth must be in 0..16, got {self.max_depth!r}")
        if self.spp_k is not None and not 1 <= self.spp_k <= 16:
            raise ValueError(f"spp_k must be in 1..16, got {self.spp_k!r}")

    @property
    def lanes(self) -> int:
        """Rays per work-item."""
        if not self.packet:
            return 1
        return 8 if self.fp64 else 16

    @property
    def block(self) -> tuple[int, int]:
        """The pixels (width, height) one work-item renders."""
        return abi.BLOCKS[self.lanes]

    @property
    def specialised(self) -> bool:
        return None not in (self.shadows, self.max_depth, self.spp_k)

    def build_options(self) -> list[str]:
        flags = {
            "BRASS_FP64": self.fp64,
            "BRASS_ROBUST": self.robust,
            "HAS_SPHERES": self.spheres,
            "HAS_PLANES": self.planes,
            "HAS_TRIANGLES": self.triangles,
            "HAS_ELLIPSOIDS": self.ellipsoids,
            "HAS_NORMALS": self.normals and self.triangles,
            "HAS_INSTANCES": self.instances and self.triangles,
            "SHADOWS": self.shadows,
            "MAX_DEPTH": self.max_depth,
            "SPP_K": self.spp_k,
            "MANY_LIGHTS": self.many_lights,
            "BRUTE_FORCE": not self.packet,
            # only when asked: the other variants' build options stay as they are
            "PIXEL_LIST": self.pixel_list or None,
        }
        # int() of a bool or a range-checked int: only digits reach the compiler
        options = [f"-D{name}={int(value)}" for name, value in flags.items() if value is not None]
        # -w: no compiler warnings on the user's terminal (see the module's docstring)
        return ["-w", *options, *abi.constant_options(self.lanes)]

    def describe(self, n_spheres: int, n_planes: int, n_triangles: int, n_lights: int,
                 shadows: bool, max_depth: int, spp: int, *, n_ellipsoids: int = 0,
                 n_instances: int = 0) -> str:  # fmt: skip
        """The variant string reported in a job's stats.

        ``n_triangles`` counts an instanced shape's triangles once per instance;
        ellipsoids and instances are named only when the scene has them.
        """
        extra = "".join(
            f"{name}={n} " for name, n in (("ellipsoids", n_ellipsoids), ("instances", n_instances))
            if n
        )  # fmt: skip
        return (
            f"spheres={n_spheres} planes={n_planes} triangles={n_triangles} {extra}"
            f"lights={n_lights} shadows={int(shadows)} depth={max_depth} spp={spp} "
            f"{'fp64' if self.fp64 else 'fp32'}"
            f"{'' if self.robust else ' naive'}{'' if self.specialised else ' generic'}"
            f"{'' if self.packet else ' plain'}"
        )


_INCLUDE = re.compile(r'^#include "([A-Za-z0-9_]+\.h)"$', re.MULTILINE)


@cache
def kernel_source(name: str = "trace.cl") -> str:
    """The kernel's source with its local headers (and the generated ``params.h``) inlined.

    Inlining keeps the text self-contained, so that the build caches, which
    hash the source text, see a change to a header or a parameter table too.
    """
    base = resources.files("kernels").joinpath("cl")
    seen: set[str] = set()

    def inline(match: re.Match) -> str:
        header = match.group(1)
        if header in seen:  # each header once; they carry include guards too
            return ""
        seen.add(header)
        if header == "params.h":
            return abi.params_header()
        return _INCLUDE.sub(inline, base.joinpath(header).read_text())

    return _INCLUDE.sub(inline, base.joinpath(name).read_text())


@dataclass(frozen=True)
class ProgramKey:
    """What a program binary is valid for; ``key`` names it (64 hex digits)."""

    device: str
    driver: str
    source_sha256: str
    options: str

    @property
    def key(self) -> str:
        fields = (self.device, self.driver, self.source_sha256, self.options)
        return hashlib.sha256("\0".join(fields).encode()).hexdigest()

    @classmethod
    def of(cls, device: cl.Device, options: list[str]) -> ProgramKey:
        platform = device.platform
        return cls(
            device=device.name,
            driver=f"{platform.name}; {platform.version}; {device.driver_version}",
            source_sha256=hashlib.sha256(kernel_source().encode()).hexdigest(),
            options=" ".join(options),
        )


class BinaryStore(Protocol):
    """Program binaries shared between processes and hosts (:mod:`jobs.binaries`)."""

    def fetch(self, key: str) -> tuple[bytes, str] | None:
        """``(binary, its recorded sha256)``, or None."""

    def put(self, pkey: ProgramKey, binary: bytes) -> None:
        """Store ``binary`` under ``pkey.key`` unless one is stored (too large: skip)."""

    def discard(self, key: str) -> None:
        """Drop a binary that failed its check."""


_binary_store: BinaryStore | None = None


def use_binary_store(store: BinaryStore | None) -> None:
    """Share binaries through ``store`` from now on (None: stop); one per process."""
    global _binary_store
    _binary_store = store


def binary_cache_dir() -> Path:
    """This host's program binaries: ``brass-programs`` in PoCL's cache directory
    (``POCL_CACHE_DIR``, else ``$XDG_CACHE_HOME/pocl/kcache``), so one variable moves
    or empties both."""
    pocl = os.environ.get("POCL_CACHE_DIR")
    if not pocl:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        pocl = os.path.join(base, "pocl", "kcache")
    return Path(pocl) / "brass-programs"


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _disk_fetch(pkey: ProgramKey) -> tuple[bytes, str] | None:
    """A file is the binary's sha256 (64 hex digits), a newline, the binary."""
    try:
        data = (binary_cache_dir() / f"{pkey.key}.bin").read_bytes()
    except OSError:
        return None
    return data[65:], data[:64].decode("ascii", "replace")


def _disk_save(pkey: ProgramKey, binary: bytes) -> None:
    path = binary_cache_dir() / f"{pkey.key}.bin"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(path, _sha256(binary).encode() + b"\n" + binary, durable=False)
    except OSError as exc:  # a cache: the next build saves it again
        log.warning("cannot cache the program binary in %s: %s", path.parent, exc)


def _disk_discard(key: str) -> None:
    (binary_cache_dir() / f"{key}.bin").unlink(missing_ok=True)


def _store_fetch(pkey: ProgramKey):
    if _binary_store is None:
        return None
    try:
        return _binary_store.fetch(pkey.key)
    except Exception as exc:  # the store is down: build instead
        log.warning("cannot read program binaries from the store: %s", exc)
        return None


def _store_save(pkey: ProgramKey, binary: bytes) -> None:
    if _binary_store is None:
        return
    try:
        _binary_store.put(pkey, binary)
    except Exception as exc:  # sharing is an optimisation: the job goes on
        log.warning("cannot store the program binary: %s", exc)


def _store_discard(key: str) -> None:
    if _binary_store is not None:
        try:
            _binary_store.discard(key)
        except Exception as exc:
            log.warning("cannot drop a bad program binary from the store: %s", exc)


_TIERS = (("disk", _disk_fetch, _disk_discard), ("store", _store_fetch, _store_discard))


def _load(ctx: cl.Context, pkey: ProgramKey, options: list[str]):
    """The program from the first verified binary of the disk or the store, and where
    it came from; ``(None, None)`` when neither has a good one."""
    device = ctx.devices[0]
    for origin, fetch, discard in _TIERS:
        found = fetch(pkey)
        if found is None:
            continue
        binary, recorded = found
        if _sha256(binary) != recorded:
            log.warning("program binary %s from the %s: hash mismatch, refused", pkey.key, origin)
            discard(pkey.key)
            continue
        try:
            program = _compile(cl.Program(ctx, [device], [binary]), options)
        except cl.Error as exc:
            log.warning("program binary %s from the %s refused: %s", pkey.key, origin, exc)
            discard(pkey.key)
            continue
        if origin == "store":
            _disk_save(pkey, binary)
        return program, origin
    return None, None


def _compile(program: cl.Program, options: list[str]) -> cl.Program:
    """``program`` built with ``options`` (cl.Error if it fails); what the compiler
    said of a build that succeeded is logged at debug level, one entry per device."""
    program = program.build(options=options)
    if log.isEnabledFor(logging.DEBUG):
        for device in program.get_info(cl.program_info.DEVICES):
            text = program.get_build_info(device, cl.program_build_info.LOG)
            if text.strip():
                log.debug("build log on %s (%d lines):\n%s", device.name,
                          text.count("\n") + 1, text.strip())  # fmt: skip
    return program


def _build(ctx: cl.Context, options: list[str]) -> tuple[cl.Program, str]:
    """The program for ``options``, from a binary if one is found, else compiled (and
    its binary saved for the next process)."""
    if len(ctx.devices) != 1:  # binaries are per device: compile for several
        return _compile(cl.Program(ctx, kernel_source()), options), "built"
    pkey = ProgramKey.of(ctx.devices[0], options)
    program, origin = _load(ctx, pkey, options)
    if program is not None:
        return program, origin
    program = _compile(cl.Program(ctx, kernel_source()), options)
    # Asking for the binary makes PoCL compile the generic work-group functions now,
    # which the first launch would otherwise do: no time is added to a render.
    (binary,) = program.get_info(cl.program_info.BINARIES)
    _disk_save(pkey, binary)
    _store_save(pkey, binary)
    return program, "built"


_cache: WeakKeyDictionary[cl.Context, dict[tuple, cl.Program]] = WeakKeyDictionary()
_lock = threading.Lock()
# One lock per (devices, options) in this process: a thread asking for a program that
# another thread is building (the worker while its prewarm thread, on a context of its
# own, builds it) waits for that build and then loads its binary, instead of
# compiling it a second time.
_building: dict[tuple, threading.Lock] = {}


def _cached(ctx: cl.Context, key: tuple) -> cl.Program | None:
    with _lock:
        return _cache.setdefault(ctx, {}).get(key)


def build_program(
    ctx: cl.Context, features: Features, *, extra_options: tuple[str, ...] = ()
) -> tuple[cl.Program, str]:
    """The program for ``features`` on ``ctx`` and where it came from (one of
    :data:`ORIGINS`; see the module docstring). Safe from several threads.

    ``extra_options`` are fixed compiler flags chosen by our own code (such as
    ``-cl-fast-relaxed-math``), never user text.
    """
    key = (features, extra_options)
    if (program := _cached(ctx, key)) is not None:
        return program, "memory"
    if features.fp64 and any("cl_khr_fp64" not in d.extensions for d in ctx.devices):
        raise RuntimeError(
            "precision 'fp64' needs an OpenCL device with cl_khr_fp64; "
            f"{ctx.devices[0].name} has none: use precision 'fp32'"
        )
    options = [*features.build_options(), "-cl-std=CL1.2", *extra_options]
    with _lock:
        devices = tuple(d.int_ptr for d in ctx.devices)
        building = _building.setdefault((devices, tuple(options)), threading.Lock())
    with building:
        if (program := _cached(ctx, key)) is not None:
            return program, "memory"
        program, origin = _build(ctx, options)
        with _lock:
            _cache.setdefault(ctx, {})[key] = program
    return program, origin
