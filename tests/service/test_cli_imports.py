"""What a ``brass render`` process imports, and that its PNG is the pixels of the old path.

Each render runs ``main`` of ``service.cli`` in a fresh interpreter (as ``python -m
service`` does), with no ``BRASS_*`` variable in its environment, and reports the
modules it loaded. The PNG it writes is compared with the one OpenImageIO wrote from
the same floats before PNG moved to :mod:`kernels.png`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np
import OpenImageIO as oiio
import pytest

from kernels.image import quantize, read_image
from kernels.render import Renderer
from kernels.scene import parse_scene
from service.cli import COMMANDS, GROUPS, build_parser
from service.cli.common import renderer_settings
from service.settings import Settings
from tests.conftest import EXAMPLES, ROOT

# Never loaded by a brass render (the settings, the service, the job store).
NOT_FOR_RENDER = ("sqlalchemy", "fastapi", "uvicorn", "pydantic_settings", "service.api",
                  "service.settings", "jobs", "httpx")  # fmt: skip

_RUN = """
import json, sys
from service.cli import main
code = main(sys.argv[2:])
with open(sys.argv[1], "w") as f:
    json.dump({"code": code, "modules": sorted(sys.modules)}, f)
"""


def clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.upper().startswith("BRASS_")}
    return {**env, "PYTHONPATH": str(ROOT)}


def render_modules(tmp_path, *args: str, env=None) -> set[str]:
    """The modules a ``brass ARGS`` process loaded (it must exit 0)."""
    report = tmp_path / "modules.json"
    proc = subprocess.run(
        [sys.executable, "-c", _RUN, str(report), *args],
        capture_output=True, text=True, env=env or clean_env(), cwd=ROOT, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(report.read_text())
    assert result["code"] == 0
    return set(result["modules"])


def loaded(modules: set[str], package: str) -> bool:
    return any(m == package or m.startswith(package + ".") for m in modules)


def small_scene(tmp_path, width=64, height=40):
    doc = json.loads((EXAMPLES / "spheres-floor.json").read_text())
    doc["camera"].update(width=width, height=height)
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(doc))
    return path, parse_scene(doc)


def oiio_png(path, pixels: np.ndarray) -> None:
    """The old path: OpenImageIO's PNG writer on the quantised pixels."""
    out = oiio.ImageOutput.create("png")
    height, width, _ = pixels.shape
    assert out.open(str(path), oiio.ImageSpec(width, height, 3, "uint8"))
    assert out.write_image(np.ascontiguousarray(pixels))
    assert out.close()


@pytest.mark.parametrize("quantization", ["round", "truncate"])
def test_render_to_png_loads_no_service_module_and_keeps_the_pixels(tmp_path, quantization):
    scene_path, scene = small_scene(tmp_path)
    out = tmp_path / "out.png"
    modules = render_modules(tmp_path, "render", str(scene_path), "-o", str(out), "-q",
                             "--quantization", quantization)  # fmt: skip
    for package in (*NOT_FOR_RENDER, "OpenImageIO"):
        assert not loaded(modules, package), f"brass render to PNG imported {package}"
    assert loaded(modules, "pyopencl") and loaded(modules, "kernels.png")

    old = tmp_path / "old.png"
    oiio_png(old, quantize(Renderer().render(scene).image, quantization))
    new_pixels, meta = read_image(out)
    old_pixels, _ = read_image(old)
    assert np.array_equal(new_pixels, old_pixels)  # every 8-bit value the same
    assert meta["brass:quantization"] == quantization
    assert meta["oiio:ColorSpace"] == read_image(old)[1]["oiio:ColorSpace"]


def test_render_to_exr_loads_openimageio_only(tmp_path):
    scene_path, _ = small_scene(tmp_path, 16, 8)
    modules = render_modules(tmp_path, "render", str(scene_path), "-o", str(tmp_path / "a.exr"),
                             "-q")  # fmt: skip
    assert loaded(modules, "OpenImageIO")
    for package in NOT_FOR_RENDER:
        assert not loaded(modules, package), f"brass render to EXR imported {package}"


def test_a_brass_variable_still_goes_through_the_settings(tmp_path):
    scene_path, _ = small_scene(tmp_path, 16, 8)
    env = {**clean_env(), "BRASS_TILE_ROWS": "4"}
    modules = render_modules(tmp_path, "render", str(scene_path), "-o", str(tmp_path / "a.png"),
                             "-q", env=env)  # fmt: skip
    assert loaded(modules, "service.settings")
    assert not loaded(modules, "sqlalchemy")  # the settings no longer load the job store


def test_renderer_settings_without_brass_variables_are_the_settings_defaults(monkeypatch):
    for name in list(os.environ):
        if name.upper().startswith("BRASS_"):
            monkeypatch.delenv(name)
    defaults = Settings()
    assert renderer_settings() == (defaults.device, defaults.tile_rows)
    monkeypatch.setenv("BRASS_DEVICE", "pthread")
    monkeypatch.setenv("BRASS_TILE_ROWS", "7")
    assert renderer_settings() == ("pthread", 7)


def test_the_command_table_names_each_groups_commands():
    for group in GROUPS:
        parser = build_parser((group,))
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        assert {c for c, g in COMMANDS.items() if g == group} == set(sub.choices), group


def test_help_lists_every_command():
    proc = subprocess.run(
        [sys.executable, "-m", "service", "--help"],
        capture_output=True, text=True, env=clean_env(), cwd=ROOT, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0
    for command in COMMANDS:
        assert command in proc.stdout
