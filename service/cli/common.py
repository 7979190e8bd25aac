"""What every ``brass`` command shares: exit codes, error output, settings, arguments.

Exit codes: 0 success; 1 a failed render or job, an unreachable device or server;
2 bad arguments, settings or a refused scene (with the field or setting named,
never a traceback).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2

__all__ = [
    "EXIT_FAILED",
    "EXIT_OK",
    "EXIT_USAGE",
    "UsageError",
    "add_override_options",
    "scene_overrides",
    "fail",
    "load_settings",
    "output_format",
    "positive_float",
    "positive_int",
    "read_scene_file",
    "renderer_settings",
]


class UsageError(Exception):
    """A bad argument or setting: ``main`` prints it and exits 2."""


def fail(code: int, message: str) -> int:
    """Print ``brass: message`` on stderr; return ``code`` (the command's exit status)."""
    print(f"brass: {message}", file=sys.stderr)
    return code


def load_settings(**overrides):
    """Settings from the ``BRASS_*`` environment with the given flags on top
    (None: the flag was not given). A bad value raises :class:`UsageError` naming
    the setting and its variable."""
    from pydantic import ValidationError

    from service.settings import Settings

    given = {k: v for k, v in overrides.items() if v is not None}
    try:
        settings = Settings(**given)
        settings.token_value  # noqa: B018 -- reads token_file now, so a bad one is a usage error
    except ValidationError as exc:
        lines = "\n".join(
            f"  {_setting_name(e['loc'])}: {e['msg']} (got {e.get('input')!r})"
            for e in exc.errors()
        )
        raise UsageError(f"bad settings (flags or BRASS_* variables):\n{lines}") from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return settings


def renderer_settings() -> tuple[str | None, int | None]:
    """``(device, tile_rows)`` for ``brass render`` and ``brass devices``: the settings'
    values, as a worker gets them.

    With no ``BRASS_*`` variable in the environment these are the settings'
    defaults, both None (the renderer's own choice; ``tests/service/test_cli_imports.py``
    checks them against :class:`service.settings.Settings`), so the settings machinery
    (pydantic-settings) is loaded only when there is something for it to read, and a
    bad value of any setting still exits 2 naming it."""
    if not any(name.upper().startswith("BRASS_") for name in os.environ):
        return None, None
    settings = load_settings()
    return settings.device, settings.tile_rows


def _setting_name(loc: tuple) -> str:
    name = str(loc[0]) if loc else "settings"
    return f"{name} (BRASS_{name.upper()})" if loc else name


def output_format(path: str) -> str:
    """The image format named by ``-o PATH``'s extension."""
    from kernels.formats import format_from_path

    try:
        return format_from_path(path)
    except ValueError as exc:
        raise UsageError(f"-o {path}: {exc}") from None


def read_scene_file(path: str) -> bytes:
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise UsageError(f"cannot read {path}: {exc.strerror}") from None


def positive_int(text: str) -> int:
    """An argparse ``type``: an integer ≥ 1 (argparse names the option and exits 2)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def positive_float(text: str) -> float:
    """An argparse ``type``: a number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be greater than 0, got {text}")
    return value


# The flags that set one scene field each: (flag, field path, argparse type, help).
FIELD_FLAGS = (
    ("--width", "camera.width", positive_int, "camera.width (pixels)"),
    ("--height", "camera.height", positive_int, "camera.height (pixels)"),
    ("--spp", "render.samples_per_pixel", positive_int, "render.samples_per_pixel (1, 4, 9, …)"),
    ("--depth", "render.max_depth", int, "render.max_depth (mirror bounces, 0 to 16)"),
    ("--precision", "render.precision", str, "render.precision (fp32 or fp64)"),
    ("--max-error", "render.max_error", float,
     "render.max_error (the share of pixels beyond 2/255 of fp64 tolerated: an fp32 "
     "render whose estimated 95 % bound is over it is rendered again in fp64)"),
)  # fmt: skip


def add_override_options(p: argparse.ArgumentParser) -> None:
    """``--width/--height/--spp/--depth/--precision/--max-error`` and ``-D PATH=VALUE``."""
    g = p.add_argument_group("scene overrides (validated like the scene; errors name the field)")
    for flag, _path, kind, text in FIELD_FLAGS:
        g.add_argument(flag, type=kind, help=f"override {text}")
    g.add_argument(
        "-D",
        dest="define",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="set any field: -D camera.fov_y=30 -D 'objects[0].center=[0,1,0]' "
        "(VALUE is JSON, else a string; repeatable; the flags above win)",
    )


def scene_overrides(args: argparse.Namespace) -> dict:
    """``{field path: value}`` from ``-D`` then the field flags (the flags win)."""
    from brass.scene import parse_path, parse_value

    overrides = {}
    for item in args.define:
        path, sep, text = item.partition("=")
        if not sep or not path.strip():
            raise UsageError(f"-D {item}: write it as PATH=VALUE (for example camera.fov_y=30)")
        try:
            parse_path(path.strip())
        except ValueError as exc:
            raise UsageError(f"-D {item}: {exc}") from None
        overrides[path.strip()] = parse_value(text)
    for flag, path, _kind, _text in FIELD_FLAGS:
        value = getattr(args, flag[2:].replace("-", "_"))
        if value is not None:
            overrides[path] = value
    return overrides
