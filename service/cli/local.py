"""``brass render``, ``brass devices``, ``brass schema``: the renderer on this machine.

Nothing here needs the job store or the server. ``--device`` falls back to the
``BRASS_DEVICE`` setting (read through :func:`service.cli.common.renderer_settings`,
so a bad ``BRASS_*`` value exits 2 naming it). ``brass render`` to PNG imports no
settings, service, job store or OpenImageIO module (``tests/service/test_cli_imports.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from service.cli import common
from service.cli.common import EXIT_FAILED, EXIT_OK, EXIT_USAGE, fail
from service.cli.progress import Progress

__all__ = ["register"]


def _device(args: argparse.Namespace) -> str | None:
    """``--device``, else the ``BRASS_DEVICE`` setting."""
    return args.device if args.device is not None else common.renderer_settings()[0]


def cmd_render(args: argparse.Namespace) -> int:
    """Render a scene file locally and write the image (whole, or not at all)."""
    from brass.scene import load_scene
    from kernels.error_estimate import describe
    from kernels.scene import SceneError

    fmt = common.output_format(args.output)
    overrides = common.scene_overrides(args)
    try:
        scene = load_scene(args.scene, overrides)
    except OSError as exc:
        return fail(EXIT_USAGE, f"cannot read {args.scene}: {exc.strerror}")
    except SceneError as exc:
        lines = "\n".join(f"  {e}" for e in exc.errors)
        return fail(EXIT_USAGE, f"{args.scene} is not a valid scene:\n{lines}")
    if args.frames is not None or scene.frames is not None:
        from service.cli.frames import render_frames

        return render_frames(args, scene, fmt)
    try:
        stats = _render_and_write(args, scene, fmt)
    except KeyboardInterrupt:
        # write_image renames a finished temporary file into place and removes it
        # on any exception, so an interrupt here leaves no file at args.output.
        return fail(130, f"interrupted: {args.output} not written")
    if isinstance(stats, int):
        return stats
    cam = scene.camera
    print(
        f"{args.output}: {cam.width}x{cam.height}, {stats['kernel']}\n"
        f"  render {stats['render_seconds'] * 1e3:.1f} ms "
        f"(build {stats['build_seconds'] * 1e3:.1f} ms{'' if stats['program_built'] else ', cached'}, "
        f"kernel {stats['kernel_seconds'] * 1e3:.1f} ms), "
        f"{stats['mrays_per_s']:.1f} Mrays/s on {stats['device']}"
    )
    if (line := describe(stats)) is not None:
        print(line)
    return EXIT_OK


def _render_and_write(args: argparse.Namespace, scene, fmt: str) -> dict | int:
    """Render with a progress bar, write the image: its stats, or an exit status."""
    from kernels.error_budget import check_error
    from kernels.image import write_image
    from kernels.render import Renderer, RenderError

    device, tile_rows = common.renderer_settings()  # BRASS_DEVICE, BRASS_TILE_ROWS
    device = args.device if args.device is not None else device
    try:
        with Progress("render", enabled=not args.quiet) as bar:
            renderer = Renderer(device)
            result = renderer.render(scene, robust=not args.naive, progress=bar.update,
                                     tile_rows=tile_rows)  # fmt: skip
            if not args.naive:  # the estimate and budget of a worker (kernels/error_budget.py)
                result = check_error(renderer, scene, result, _estimate_settings(),
                                     lambda s: renderer.render(s, progress=bar.update,
                                                               tile_rows=tile_rows))  # fmt: skip
    except RenderError as exc:
        return fail(EXIT_FAILED, f"render failed: {exc}")
    except RuntimeError as exc:  # DeviceNotFound
        return fail(EXIT_FAILED, str(exc))
    stats = result.stats
    metadata = {
        "Software": "Brass 0.1.0",
        "brass:kernel": stats["kernel"],
        "brass:device": stats["device"],
        "brass:samples_per_pixel": scene.render.samples_per_pixel,
        "brass:quantization": args.quantization,
    }
    try:
        write_image(args.output, result.image, format=fmt, metadata=metadata,
                    quantization=args.quantization)  # fmt: skip
    except (OSError, ValueError) as exc:
        return fail(EXIT_FAILED, f"cannot write {args.output}: {exc}")
    return stats


def _estimate_settings():
    """A worker's estimate settings (``BRASS_ERROR_ESTIMATE*``) for ``brass render``: the
    defaults unless a ``BRASS_*`` variable is set, so that only then the settings
    machinery is loaded."""
    from kernels.error_estimate import DEFAULT_ESTIMATE

    if not any(name.upper().startswith("BRASS_") for name in os.environ):
        return DEFAULT_ESTIMATE
    return common.load_settings().estimate_settings()


def cmd_devices(args: argparse.Namespace) -> int:
    """List the OpenCL devices this machine offers."""
    from kernels.device import DeviceNotFound, list_devices, select_device

    devices = list_devices()
    if args.json:
        print(json.dumps(devices, indent=2))
        return EXIT_OK if devices else EXIT_FAILED
    if not devices:
        return fail(EXIT_FAILED, "no OpenCL device found (apt-get install pocl-opencl-icd)")
    try:
        chosen = select_device(_device(args)).name
    except DeviceNotFound as exc:
        chosen = None
        print(f"brass: {exc}", file=sys.stderr)
    for d in devices:
        mark = "*" if d["name"] == chosen else " "
        print(
            f"{mark} {d['platform']}: {d['name']}  [{d['type']}, "
            f"{d['compute_units']} compute units, fp64 {'yes' if d['fp64'] else 'no'}]"
        )
        print(f"    {d['platform_version']}")
    print("(* = the device brass uses; choose another with --device NAME or BRASS_DEVICE)")
    return EXIT_OK


def cmd_schema(args: argparse.Namespace) -> int:
    """Print the JSON Schema of the scene document."""
    from kernels.scene import scene_json_schema

    print(json.dumps(scene_json_schema(), indent=2))
    return EXIT_OK


def register(sub) -> None:
    """Add render, devices and schema to ``brass``'s subcommands."""

    p = sub.add_parser("render", help="render a scene locally", description=cmd_render.__doc__)
    p.add_argument("scene", help="scene document (JSON)")
    p.add_argument("-o", "--output", required=True, help="output image: .png .jpg .exr .tiff")
    p.add_argument("--device", default=None, help="OpenCL device name substring")
    common.add_override_options(p)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--quantization",
        choices=["round", "truncate"],
        default="round",
        help="8-bit formats: round(255·clamp(v)) (the spec) or the seed's min(255, 255·v) truncated",
    )
    p.add_argument("--naive", action="store_true", help="the textbook (non-robust) kernel variant")
    p.add_argument(
        "--frames",
        nargs="?",
        const="all",
        metavar="A-B",
        help="an animated scene: every frame, or frames A to B (or one, N), each to "
        "OUTPUT_%%04d (out.png: out_0001.png, …)",
    )
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("devices", help="list OpenCL devices", description=cmd_devices.__doc__)
    p.add_argument("--json", action="store_true")
    p.add_argument("--device", default=None, help="show which device this name selects")
    p.set_defaults(func=cmd_devices)

    p = sub.add_parser("schema", help="print the scene JSON Schema", description=cmd_schema.__doc__)
    p.set_defaults(func=cmd_schema)
