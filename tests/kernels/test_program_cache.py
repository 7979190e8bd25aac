"""Where a program comes from (kernels.program): this context's memory, this host's
binary on disk (checked against its sha256), or a build; the same image each way."""

from __future__ import annotations

import numpy as np
import pytest

from kernels.program import ProgramKey, binary_cache_dir
from kernels.render import Renderer
from kernels.scene import parse_scene


def scene(max_depth: int):
    """A small scene whose variant (max_depth) no other test module builds."""
    return parse_scene(
        {
            "version": 1,
            "camera": {"position": [0, 1, 5], "look_at": [0, 0, 0], "fov_y": 40,
                       "width": 40, "height": 24},
            "ambient_light": [0.2, 0.2, 0.2],
            "lights": [{"type": "point", "position": [-4, 5, 4]}],
            "objects": [
                {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "chrome"},
                {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0],
                 "material": "pewter"},
            ],
            "render": {"max_depth": max_depth, "shadows": True},
        }
    )  # fmt: skip


@pytest.fixture
def disk(tmp_path, monkeypatch):
    """An empty binary cache of this host (it follows POCL_CACHE_DIR)."""
    monkeypatch.setenv("POCL_CACHE_DIR", str(tmp_path / "pocl"))
    return binary_cache_dir()


def test_built_then_memory_then_disk_give_the_same_image(disk):
    first = Renderer()
    built = first.render(scene(5))
    assert built.stats["program"] == "built" and built.stats["program_built"] is True
    (saved,) = disk.glob("*.bin")  # this host's copy, named by its key

    again = first.render(scene(5))
    assert again.stats["program"] == "memory" and again.stats["program_built"] is False

    other = Renderer()  # a new context: its memory is empty, the disk is not
    loaded = other.render(scene(5))
    assert loaded.stats["program"] == "disk" and loaded.stats["program_built"] is False
    np.testing.assert_array_equal(loaded.image, built.image)  # bit for bit
    np.testing.assert_array_equal(again.image, built.image)
    assert saved.read_bytes()[64:65] == b"\n"


def test_a_corrupted_binary_on_disk_is_refused_and_rebuilt(disk):
    built = Renderer().render(scene(6))
    (saved,) = disk.glob("*.bin")
    data = bytearray(saved.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte: its sha256 no longer matches
    saved.write_bytes(bytes(data))

    rebuilt = Renderer().render(scene(6))
    assert rebuilt.stats["program"] == "built"
    np.testing.assert_array_equal(rebuilt.image, built.image)
    assert saved.read_bytes() != bytes(data)  # replaced by the good one
    assert Renderer().render(scene(6)).stats["program"] == "disk"


def test_the_key_names_device_driver_source_and_options():
    device = Renderer().device
    a = ProgramKey.of(device, ["-DMAX_DEPTH=1"])
    b = ProgramKey.of(device, ["-DMAX_DEPTH=2"])
    assert a.device == device.name and device.driver_version in a.driver
    assert len(a.source_sha256) == 64 and a.options == "-DMAX_DEPTH=1"
    assert a.key != b.key and len(a.key) == 64
    assert a.key == ProgramKey.of(device, ["-DMAX_DEPTH=1"]).key


@pytest.mark.timeout(120)
def test_a_build_from_source_writes_nothing_to_stderr(tmp_path):
    """A cold build (empty PoCL and binary caches) in a fresh process: the compiler's
    warnings, which PoCL prints on a CPU without AVX-512, reach neither fd 2 nor
    Python's warnings (``-w``, and pyopencl's CompilerWarning ignored)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "from kernels.render import Renderer\n"
        "from tests.kernels.test_program_cache import scene\n"
        "print(Renderer().render(scene(3)).stats['program'])\n"
    )
    env = {**os.environ, "POCL_CACHE_DIR": str(tmp_path / "pocl"), "PYTHONWARNINGS": "default"}
    root = Path(__file__).resolve().parents[2]
    res = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True,
                         text=True, timeout=110)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "built" and res.stderr == ""
