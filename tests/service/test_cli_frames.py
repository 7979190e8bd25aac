"""``brass render --frames`` as a user runs it (real processes, the real PoCL kernel)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from brass.scene import load_scene
from kernels.animation import scene_for_frame
from kernels.image import read_image
from kernels.render import Renderer
from tests.conftest import EXAMPLES
from tests.service.test_cli_render import brass


def animated_scene(tmp_path, width=48, height=27, end=4) -> tuple:
    doc = json.loads((EXAMPLES / "animation.json").read_text())
    doc["camera"].update(width=width, height=height)
    doc["frames"]["end"] = end
    for track in doc["animate"]:  # the example's motion, squeezed into frames 1 … end
        track["keys"][-1][0] = end
        if len(track["keys"]) == 3:
            track["keys"][1][0] = (1 + end) // 2
    path = tmp_path / "anim.json"
    path.write_text(json.dumps(doc))
    return path, doc


def test_frames_writes_one_numbered_file_per_frame(tmp_path):
    scene_path, doc = animated_scene(tmp_path)
    out = tmp_path / "out" / "shot.exr"
    out.parent.mkdir()
    res = brass("render", str(scene_path), "-o", str(out), "--frames", "2-3")
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in out.parent.iterdir()) == ["shot_0002.exr", "shot_0003.exr"]
    assert "shot_0002.exr: frame 2 (1 of 2)" in res.stdout
    assert "shot_0003.exr: frame 3 (2 of 2)" in res.stdout
    scene = load_scene(doc)
    renderer = Renderer()
    for n in (2, 3):
        image, meta = read_image(out.parent / f"shot_{n:04d}.exr")
        np.testing.assert_array_equal(image, renderer.render(scene_for_frame(scene, n)).image)
        assert int(meta["brass:frame"]) == n
    assert not np.array_equal(
        read_image(out.parent / "shot_0002.exr")[0], read_image(out.parent / "shot_0003.exr")[0]
    )


def test_overrides_apply_to_every_frame(tmp_path):
    scene_path, doc = animated_scene(tmp_path, end=3)
    out = tmp_path / "o.png"
    res = brass(
        "render", str(scene_path), "-o", str(out), "--frames", "-q",
        "--width", "32", "--height", "18", "-D", "lights[0].intensity=0.2",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    names = sorted(p.name for p in tmp_path.glob("o_*.png"))
    assert names == ["o_0001.png", "o_0002.png", "o_0003.png"]
    overridden = load_scene(doc, {"camera.width": 32, "camera.height": 18,
                                  "lights[0].intensity": 0.2})  # fmt: skip
    renderer = Renderer()
    for n in (1, 3):
        image, _ = read_image(tmp_path / f"o_{n:04d}.png")
        assert image.shape == (18, 32, 3)
        want = renderer.render(scene_for_frame(overridden, n)).image.astype(np.float64)
        np.testing.assert_allclose(image, np.floor(np.clip(want, 0, 1) * 255 + 0.5) / 255, atol=1e-7)  # fmt: skip


@pytest.mark.parametrize(
    ("args", "words"),
    [
        ((), "render it with --frames"),
        (("--frames", "9"), "none of the scene's frames (1 to 4, step 1)"),
        (("--frames", "two"), "write all, a frame (7) or a range (3-7)"),
    ],
)
def test_frame_choices_that_cannot_work_exit_2(tmp_path, args, words):
    scene_path, _ = animated_scene(tmp_path)
    res = brass("render", str(scene_path), "-o", str(tmp_path / "x.png"), *args)
    assert res.returncode == 2 and words in res.stderr, res.stderr
    assert list(tmp_path.glob("x*")) == []


def test_a_still_scene_with_frames_and_a_bad_frame_exit_2(tmp_path):
    res = brass("render", str(EXAMPLES / "brass-sphere.json"), "-o", str(tmp_path / "x.png"), "--frames")  # fmt: skip
    assert res.returncode == 2 and "has no frames" in res.stderr
    scene_path, doc = animated_scene(tmp_path)
    doc["animate"].append({"path": "objects[0].radius", "keys": [[1, 1.0], [5, -1.0]]})
    scene_path.write_text(json.dumps(doc))
    res = brass("render", str(scene_path), "-o", str(tmp_path / "x.png"), "--frames")
    assert res.returncode == 2
    assert "animate[4].keys: frame 3: objects[0].radius: must be > 0" in res.stderr
    assert list(tmp_path.glob("x*")) == []


@pytest.mark.slow
def test_ctrl_c_keeps_the_finished_frames_and_leaves_no_partial_one(tmp_path):
    """SIGINT while frame 2 renders: exit 130, frame 1 whole, nothing else on disk."""
    import os
    import signal
    import subprocess
    import sys

    from tests.conftest import ROOT
    from tests.service.conftest import heavy_scene

    doc = heavy_scene(160, 120, spp=64)
    doc["frames"] = {"start": 1, "end": 3}
    doc["animate"] = [{"path": "camera.fov_y", "keys": [[1, 45], [3, 30]]}]
    scene_path = tmp_path / "heavy.json"
    scene_path.write_text(json.dumps(doc))
    out = tmp_path / "out" / "h.png"
    out.parent.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "BRASS_TILE_ROWS": "8"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "render", str(scene_path), "-o", str(out), "--frames"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    line = proc.stdout.readline()  # frame 1 written
    assert "h_0001.png: frame 1 (1 of 3)" in line, line + proc.stderr.read()
    while "frame 2" not in proc.stderr.readline():  # frame 2's first tile is done
        pass
    proc.send_signal(signal.SIGINT)
    rest = proc.stderr.read()
    assert proc.wait(timeout=60) == 130, rest
    assert "interrupted: 1 of 3 frames written" in rest and "Traceback" not in rest
    assert [p.name for p in out.parent.iterdir()] == ["h_0001.png"]
    assert read_image(out.parent / "h_0001.png")[0].shape == (120, 160, 3)
