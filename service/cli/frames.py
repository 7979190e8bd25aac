"""``brass render --frames``: the frames of an animated scene, one numbered file each.

``-o out.png`` writes ``out_0001.png``, ``out_0002.png``, … (the frame number, at least
four digits). Every file is written atomically (``kernels.image.write_image``), so an
interrupt leaves the finished frames and no partial one. One OpenCL context serves
every frame: the program is built once.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from service.cli import common
from service.cli.common import EXIT_FAILED, EXIT_OK, EXIT_USAGE, UsageError, fail
from service.cli.progress import Progress

__all__ = ["frame_path", "render_frames", "selected_frames"]

_RANGE = re.compile(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?")


def selected_frames(text: str, scene) -> list[int]:
    """The scene's frames that ``--frames TEXT`` picks: ``all``, ``N`` or ``A-B``
    (inclusive). Raises :class:`UsageError` naming what to write."""
    numbers = scene.frames.numbers()
    if text == "all":
        return numbers
    m = _RANGE.fullmatch(text)
    if not m:
        raise UsageError(f"--frames {text}: write all, a frame (7) or a range (3-7)")
    first = int(m.group(1))
    last = int(m.group(2)) if m.group(2) else first
    chosen = [n for n in numbers if first <= n <= last]
    if not chosen:
        f = scene.frames
        raise UsageError(
            f"--frames {text}: none of the scene's frames ({f.start} to {f.end}, "
            f"step {f.step}) is in it"
        )
    return chosen


def frame_path(output: str, frame: int) -> Path:
    """``out.png`` and frame 7 → ``out_0007.png`` (beside ``out.png``)."""
    path = Path(output)
    return path.with_name(f"{path.stem}_{frame:04d}{path.suffix}")


def render_frames(args: argparse.Namespace, scene, fmt: str) -> int:
    """Render the frames ``args.frames`` selects and write each; the exit status."""
    if scene.frames is None:
        return fail(EXIT_USAGE, f"--frames: {args.scene} has no frames (it is a still scene)")
    if args.frames is None:
        f = scene.frames
        return fail(
            EXIT_USAGE,
            f"{args.scene} is animated (frames {f.start} to {f.end}, step {f.step}): "
            "render it with --frames (all of them) or --frames 3-7",
        )
    numbers = selected_frames(args.frames, scene)
    from kernels.render import Renderer, RenderError

    settings = common.load_settings()  # BRASS_DEVICE and BRASS_TILE_ROWS, as a worker's
    device = args.device if args.device is not None else settings.device
    from kernels.scene import SceneError

    written = 0
    try:
        renderer = Renderer(device)
        for n in numbers:
            place = f"{written + 1} of {len(numbers)}"
            _render_one(args, scene, n, fmt, renderer, settings.tile_rows, place)
            written += 1
    except SceneError as exc:  # a mesh file's frame, checked once the file is read
        return fail(EXIT_USAGE, f"{args.scene}: {exc}")
    except KeyboardInterrupt:
        return fail(
            130, f"interrupted: {written} of {len(numbers)} frames written, no partial file"
        )
    except RenderError as exc:
        return fail(EXIT_FAILED, f"render failed: {exc}")
    except RuntimeError as exc:  # DeviceNotFound
        return fail(EXIT_FAILED, str(exc))
    except OSError as exc:
        return fail(EXIT_FAILED, f"cannot write a frame: {exc}")
    return EXIT_OK


def _render_one(args, scene, frame: int, fmt: str, renderer, tile_rows, place: str) -> None:
    """Render frame ``frame`` and write it atomically; prints its line (``place``: 2 of 5)."""
    from kernels.animation import scene_for_frame
    from kernels.image import write_image

    still = scene_for_frame(scene, frame)
    path = frame_path(args.output, frame)
    with Progress(f"frame {frame}", enabled=not args.quiet) as bar:
        result = renderer.render(still, robust=not args.naive, progress=bar.update,
                                 tile_rows=tile_rows)  # fmt: skip
    stats = result.stats
    metadata = {
        "Software": "Brass 0.1.0",
        "brass:kernel": stats["kernel"],
        "brass:device": stats["device"],
        "brass:samples_per_pixel": still.render.samples_per_pixel,
        "brass:quantization": args.quantization,
        "brass:frame": frame,
    }
    write_image(path, result.image, format=fmt, metadata=metadata, quantization=args.quantization)
    print(
        f"{path}: frame {frame} ({place}), {still.camera.width}x{still.camera.height}, "
        f"render {stats['render_seconds'] * 1e3:.1f} ms, {stats['mrays_per_s']:.1f} Mrays/s",
        flush=True,
    )
