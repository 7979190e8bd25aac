"""`brass render`, `brass devices` and `brass schema` as a user runs them (real processes)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from kernels.image import read_image
from kernels.render import Renderer
from kernels.scene import parse_scene
from tests.conftest import EXAMPLES, ROOT


def brass(*args, env=None, cwd=None):
    """``brass ARGS`` from ``cwd`` (the package is not installed: it is found on PYTHONPATH)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *args],
        capture_output=True, text=True, env=env, cwd=cwd, timeout=120,
    )  # fmt: skip


def small_scene(tmp_path, name="spheres-floor.json", width=96, height=54):
    doc = json.loads((EXAMPLES / name).read_text())
    doc["camera"].update(width=width, height=height)
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path, parse_scene(doc)


@pytest.mark.parametrize("ext", ["png", "exr", "tiff", "jpg"])
def test_render_writes_each_format(tmp_path, ext):
    scene_path, scene = small_scene(tmp_path)
    out = tmp_path / f"out.{ext}"
    res = brass("render", str(scene_path), "-o", str(out))
    assert res.returncode == 0, res.stderr
    assert re.search(r"[\d.]+ Mrays/s", res.stdout) and "render" in res.stdout
    image, meta = read_image(out)
    assert image.shape == (54, 96, 3)
    direct = Renderer().render(scene).image
    if ext in ("exr", "tiff"):
        np.testing.assert_array_equal(image, direct)  # float formats keep the floats
    elif ext == "png":
        want = np.floor(np.clip(direct.astype(np.float64), 0, 1) * 255 + 0.5) / 255
        np.testing.assert_allclose(image, want, atol=1e-7)
    if ext in ("exr", "png"):
        assert meta["brass:kernel"].startswith("spheres=3 planes=1")


def test_truncate_quantization_is_the_seeds(tmp_path):
    scene_path, scene = small_scene(tmp_path, "brass-sphere.json")
    out = tmp_path / "seed.png"
    assert (
        brass("render", str(scene_path), "-o", str(out), "--quantization", "truncate").returncode
        == 0
    )
    image, _ = read_image(out)
    direct = Renderer().render(scene).image.astype(np.float64)
    want = np.minimum(255, np.maximum(0, 255 * direct)).astype(np.int64) / 255
    np.testing.assert_allclose(image, want, atol=1e-7)


def test_bad_scene_exits_2_with_paths_and_no_traceback(tmp_path):
    doc = json.loads((EXAMPLES / "brass-sphere.json").read_text())
    doc["objects"][0]["radius"] = -1
    doc["camera"]["fov"] = 30
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    res = brass("render", str(bad), "-o", str(tmp_path / "x.png"))
    assert res.returncode == 2
    assert "objects[0].radius: must be > 0" in res.stderr
    assert "camera.fov" in res.stderr
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["missing.json", "-o", "x.png"], "cannot read missing.json"),
        (["{scene}", "-o", "x.bmp"], "-o x.bmp"),
    ],
)
def test_usage_errors_exit_2(tmp_path, args, message):
    scene_path, _ = small_scene(tmp_path)
    args = [a.replace("{scene}", str(scene_path)) for a in args]
    res = brass("render", *args, cwd=tmp_path)
    assert res.returncode == 2 and message in res.stderr and "Traceback" not in res.stderr


def test_second_process_reuses_the_built_program(tmp_path):
    """PoCL's disk cache: a second `brass render` of the same kind of scene skips the compiler."""
    scene_path, _ = small_scene(tmp_path, "brass-sphere.json")
    env = {"POCL_CACHE_DIR": str(tmp_path / "pocl-cache")}
    times = []
    for i in range(2):
        res = brass("render", str(scene_path), "-o", str(tmp_path / f"{i}.png"), env=env)
        assert res.returncode == 0, res.stderr
        times.append(float(re.search(r"build ([\d.]+) ms", res.stdout).group(1)))
    cold, warm = times
    # Measured here: about 700 ms cold, 20-60 ms warm; a 3x margin keeps it robust on a busy box
    assert warm < cold / 3, times


def test_devices_lists_pocl_and_marks_the_choice():
    res = brass("devices")
    assert res.returncode == 0
    assert re.search(r"^\* .*pthread", res.stdout, re.M)
    listed = json.loads(brass("devices", "--json").stdout)
    assert any(d["fp64"] for d in listed) and all("pthread" in d["name"] for d in listed)


def test_unknown_device_name_fails_clearly(tmp_path):
    scene_path, _ = small_scene(tmp_path)
    res = brass("render", str(scene_path), "-o", str(tmp_path / "x.png"), "--device", "nvidia")
    assert res.returncode == 1 and "no OpenCL device matches 'nvidia'" in res.stderr


def test_schema_is_json_schema():
    schema = json.loads(brass("schema").stdout)
    assert schema["$schema"].startswith("https://json-schema.org/")
    assert "Sphere" in schema["$defs"] and "camera" in schema["properties"]
