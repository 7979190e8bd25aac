"""The ``brass`` command line.

``brass render SCENE.json -o OUT.png`` renders locally; ``brass devices``
lists the OpenCL devices; ``brass schema`` prints the scene document's JSON
Schema.  The service's commands (``serve``, ``worker``, ``submit``, ``jobs``)
are registered from :mod:`service.commands`.

Exit codes: 0 success, 1 a failed render or an unreachable device,
2 a bad scene or bad arguments (with the field paths, never a traceback).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def _fail(code: int, message: str) -> int:
    print(f"brass: {message}", file=sys.stderr)
    return code


class UsageError(Exception):
    """A bad argument: ``main`` prints it and exits 2."""


def output_format(path: str) -> str:
    """The image format named by ``-o PATH``'s extension."""
    from kernels.image import format_from_path

    try:
        return format_from_path(path)
    except ValueError as exc:
        raise UsageError(f"-o {path}: {exc}") from None


def read_scene_file(path: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise UsageError(f"cannot read {path}: {exc.strerror}") from None


def cmd_render(args: argparse.Namespace) -> int:
    """Render a scene file locally and write the image."""
    from kernels.image import write_image
    from kernels.meshresolve import resolve_meshes
    from kernels.render import Renderer, RenderError
    from kernels.scene import SceneError, parse_scene

    fmt = output_format(args.output)
    data = read_scene_file(args.scene)
    try:
        scene = parse_scene(data)
    except SceneError as exc:
        lines = "\n".join(f"  {e}" for e in exc.errors)
        return _fail(EXIT_USAGE, f"{args.scene} is not a valid scene:\n{lines}")
    overrides = {}
    if args.precision:
        overrides["precision"] = args.precision
    if args.spp:
        overrides["samples_per_pixel"] = args.spp
    if overrides:
        try:
            doc = scene.model_dump(mode="json")
            doc["render"].update(overrides)
            scene = parse_scene(doc)
        except SceneError as exc:
            return _fail(EXIT_USAGE, "; ".join(str(e) for e in exc.errors))

    try:  # file meshes resolve against the scene file's folder
        scene = resolve_meshes(scene, base_dir=Path(args.scene).resolve().parent)
    except SceneError as exc:
        lines = "\n".join(f"  {e}" for e in exc.errors)
        return _fail(EXIT_USAGE, f"{args.scene}: a mesh cannot be read:\n{lines}")
    try:
        result = Renderer(args.device).render(scene, robust=not args.naive)
    except RenderError as exc:
        return _fail(EXIT_FAILED, f"render failed: {exc}")
    except RuntimeError as exc:  # DeviceNotFound
        return _fail(EXIT_FAILED, str(exc))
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
        return _fail(EXIT_FAILED, f"cannot write {args.output}: {exc}")
    cam = scene.camera
    print(
        f"{args.output}: {cam.width}x{cam.height}, {stats['kernel']}\n"
        f"  render {stats['render_seconds'] * 1e3:.1f} ms "
        f"(build {stats['build_seconds'] * 1e3:.1f} ms{'' if stats['program_built'] else ', cached'}, "
        f"kernel {stats['kernel_seconds'] * 1e3:.1f} ms), "
        f"{stats['mrays_per_s']:.1f} Mrays/s on {stats['device']}"
    )
    return EXIT_OK


def cmd_devices(args: argparse.Namespace) -> int:
    """List the OpenCL devices this machine offers."""
    from kernels.device import DeviceNotFound, list_devices, select_device

    devices = list_devices()
    if args.json:
        print(json.dumps(devices, indent=2))
        return EXIT_OK if devices else EXIT_FAILED
    if not devices:
        return _fail(EXIT_FAILED, "no OpenCL device found (apt-get install pocl-opencl-icd)")
    try:
        chosen = select_device(args.device).name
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="brass", description="Brass: a Phong ray tracer on OpenCL"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("render", help="render a scene locally", description=cmd_render.__doc__)
    p.add_argument("scene", help="scene document (JSON)")
    p.add_argument("-o", "--output", required=True, help="output image: .png .jpg .exr .tiff")
    p.add_argument("--device", default=None, help="OpenCL device name substring")
    p.add_argument("--precision", choices=["fp32", "fp64"], help="override render.precision")
    p.add_argument("--spp", type=int, help="override render.samples_per_pixel")
    p.add_argument(
        "--quantization",
        choices=["round", "truncate"],
        default="round",
        help="8-bit formats: round(255·clamp(v)) (the spec) or the seed's min(255, 255·v) truncated",
    )
    p.add_argument("--naive", action="store_true", help="the textbook (non-robust) kernel variant")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("devices", help="list OpenCL devices", description=cmd_devices.__doc__)
    p.add_argument("--json", action="store_true")
    p.add_argument("--device", default=None, help="show which device this name selects")
    p.set_defaults(func=cmd_devices)

    p = sub.add_parser("schema", help="print the scene JSON Schema", description=cmd_schema.__doc__)
    p.set_defaults(func=cmd_schema)

    try:
        from service import commands
    except ImportError:
        commands = None
    if commands is not None and hasattr(commands, "register"):
        commands.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if hasattr(args, "device") and args.device is None:
        # The one settings class: BRASS_DEVICE picks the device when no flag does
        from service.settings import Settings

        args.device = Settings().device
    try:
        return args.func(args)
    except UsageError as exc:
        return _fail(EXIT_USAGE, str(exc))


if __name__ == "__main__":
    sys.exit(main())
