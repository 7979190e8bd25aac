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


def test_render_reports_its_error_estimate(tmp_path):
    scene_path, _ = small_scene(tmp_path)
    res = brass("render", str(scene_path), "-o", str(tmp_path / "e.png"))
    assert res.returncode == 0, res.stderr
    assert re.search(r"error: [\d.]+ % of pixels beyond 2/255 of fp64 \(95 % bound", res.stdout)
    assert "fp32: the scene asks for fp32" in res.stdout
    off = brass("render", str(scene_path), "-o", str(tmp_path / "f.png"),
                env={"BRASS_ERROR_ESTIMATE": "false"})  # fmt: skip
    assert off.returncode == 0, off.stderr
    assert "error:" not in off.stdout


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


def test_overrides_set_the_scene_fields(tmp_path):
    scene_path, _ = small_scene(tmp_path)
    out = tmp_path / "o.exr"
    res = brass("render", str(scene_path), "-o", str(out), "--width", "40", "--height", "30",
                "--depth", "1", "-D", "camera.fov_y=30", "-D", "objects[0].radius=0.5")  # fmt: skip
    assert res.returncode == 0, res.stderr
    from brass.scene import load_scene

    want = load_scene(scene_path, {"camera.width": 40, "camera.height": 30, "render.max_depth": 1,
                                   "camera.fov_y": 30, "objects[0].radius": 0.5})  # fmt: skip
    image, _ = read_image(out)
    np.testing.assert_array_equal(image, Renderer().render(want).image)


@pytest.mark.parametrize(
    "args, message",
    [
        (["-D", "camera.fov_y=200"], "camera.fov_y: must be < 180"),
        (["-D", "objects[9].radius=1"], "objects[9]: there are only"),
        (["-D", "camera.fov_y"], "write it as PATH=VALUE"),
        (["-D", "camera..fov=1"], "not a field path"),
        (["--precision", "fp16"], "render.precision"),
        (["--width", "0"], "--width"),
        (["--max-error", "2"], "render.max_error"),
    ],
)
def test_bad_overrides_exit_2_naming_the_field(tmp_path, args, message):
    scene_path, _ = small_scene(tmp_path)
    res = brass("render", str(scene_path), "-o", str(tmp_path / "x.png"), *args)
    assert res.returncode == 2 and message in res.stderr, res.stderr
    assert "Traceback" not in res.stderr and not (tmp_path / "x.png").exists()


def test_max_error_escalates_a_render_whose_estimate_is_over_it(tmp_path):
    """``--max-error 0``: no fp32 estimate's bound is 0, so the render is done again in
    fp64 and says why; the default (no budget) keeps fp32."""
    scene_path, _ = small_scene(tmp_path, width=48, height=27)
    strict = brass("render", str(scene_path), "-o", str(tmp_path / "a.png"), "--max-error", "0")
    assert strict.returncode == 0, strict.stderr
    assert "fp64: escalated: the fp32 estimate's 95 % upper bound" in strict.stdout
    assert "exceeds max_error 0" in strict.stdout
    plain = brass("render", str(scene_path), "-o", str(tmp_path / "b.png"))
    assert plain.returncode == 0 and "escalated" not in plain.stdout, plain.stdout


def test_progress_is_plain_lines_off_a_terminal(tmp_path):
    scene_path, _ = small_scene(tmp_path)
    res = brass(
        "render", str(scene_path), "-o", str(tmp_path / "p.png"), env={"BRASS_TILE_ROWS": "9"}
    )  # fmt: skip: six tiles of 9 rows
    assert res.returncode == 0, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("render:")]
    # one line per tenth done, at most: the renderer may round the tile to its packet rows
    done = [int(ln.split()[1].rstrip("%")) for ln in lines]
    assert len(done) >= 3 and done == sorted(set(done)) and done[-1] == 100, res.stderr
    assert "\x1b" not in res.stderr and "\r" not in res.stderr
    quiet = brass("render", str(scene_path), "-o", str(tmp_path / "q.png"), "-q")
    assert quiet.returncode == 0 and quiet.stderr == ""


def test_progress_is_a_bar_on_a_terminal(tmp_path):
    """stderr on a pseudo-terminal: rich draws (and redraws) a bar."""
    import pty

    scene_path, _ = small_scene(tmp_path)
    leader, follower = pty.openpty()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "BRASS_TILE_ROWS": "9"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "render", str(scene_path), "-o",
         str(tmp_path / "t.png")], stdout=subprocess.PIPE, stderr=follower, env=env,
    )  # fmt: skip
    os.close(follower)
    drawn = b""
    while True:
        try:
            chunk = os.read(leader, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        drawn += chunk
    os.close(leader)
    assert proc.wait(timeout=120) == 0
    assert b"\x1b[" in drawn and b"100%" in drawn and b"render" in drawn, drawn[-500:]


@pytest.mark.slow
def test_ctrl_c_leaves_no_partial_file(tmp_path):
    """SIGINT to a real ``brass render`` mid-render: exit 130, nothing at -o, no temporary."""
    import signal
    import time

    from tests.service.conftest import heavy_scene

    scene_path = tmp_path / "heavy.json"
    scene_path.write_text(json.dumps(heavy_scene(320, 240, spp=64)))
    out = tmp_path / "out" / "heavy.png"
    out.parent.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "BRASS_TILE_ROWS": "8"}  # 30 tiles
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "render", str(scene_path), "-o", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    first = proc.stderr.readline()  # the first tile is done: the kernel is running
    assert first.startswith("render:") and "100%" not in first, first
    proc.send_signal(signal.SIGINT)
    t0 = time.monotonic()
    rest = proc.stderr.read()
    assert proc.wait(timeout=60) == 130, rest
    assert time.monotonic() - t0 < 30
    assert "interrupted" in rest and "not written" in rest and "Traceback" not in rest
    assert list(out.parent.iterdir()) == []
