"""Animation (scene.md Revision 2): interpolation, per-frame validation, frame scenes.

Values are checked against hand-computed ones chosen to be exact in binary (quarters,
halves), so equality is exact. A frame's render is compared bit for bit with the render
of the equivalent still document, and with the float64 reference under the kernel
tests' tolerance (``tests/kernels/test_render.py``).
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from brass.scene import load_scene
from kernels.animation import (
    animatable_fields,
    check_animation,
    frame_numbers,
    interpolate,
    resolve_path,
    scene_for_frame,
)
from kernels.reference import render_reference
from kernels.scene import Scene, SceneError, SceneLimits, parse_scene
from tests.conftest import EXAMPLES
from tests.kernels.schema_check import verdicts
from tests.kernels.test_render import LSB, assert_close

IDENTITY = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]


def base(**extra) -> dict:
    """A small still scene: a sphere, a plane, a triangle, a mesh, two lights."""
    doc = {
        "version": 1,
        "camera": {"position": [0, 1, 6], "look_at": [0, 0, 0], "width": 40, "height": 30},
        "lights": [
            {"type": "point", "position": [-3, 5, 4], "intensity": 0.8},
            {"type": "directional", "direction": [1, -1, -1], "intensity": 0.3},
        ],
        "materials": {
            "matte": {
                "ambient": [0.1] * 3,
                "diffuse": [0.6] * 3,
                "specular": [0.2] * 3,
                "shininess": 8,
            }  # fmt: skip
        },
        "objects": [
            {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "brass"},
            {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "matte"},
            {
                "type": "triangle",
                "vertices": [[1, 0, 0], [2, 0, 0], [1, 1, 0]],
                "material": "ruby",
            },  # fmt: skip
            {
                "type": "mesh",
                "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]],
                "faces": [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
                "material": "matte",
            },
        ],
        "frames": {"start": 1, "end": 9},
    }
    doc.update(extra)
    return doc


def animated(*tracks, **extra) -> dict:
    return base(animate=[{"path": p, "keys": k} for p, k in tracks], **extra)


def errors_of(doc, limits=None) -> list[tuple[str, str]]:
    with pytest.raises(SceneError) as info:
        parse_scene(doc, limits)
    return [(e.path, e.message) for e in info.value.errors]


# ---------------------------------------------------------------------------
# Interpolation and clamping


def test_interpolation_is_linear_between_keys_and_clamped_outside():
    keys = np.array([0.0, 4.0, 8.0])
    values = np.array([[1.0], [3.0], [2.0]])
    at = np.array([-5, 0, 1, 2, 4, 6, 8, 100])
    got = interpolate(keys, values, at)[:, 0]
    assert got.tolist() == [1.0, 1.0, 1.5, 2.0, 3.0, 2.5, 2.0, 2.0]


def test_one_key_holds_for_every_frame():
    got = interpolate(np.array([5.0]), np.array([[7.0, 8.0, 9.0]]), np.array([1, 5, 9]))
    assert got.tolist() == [[7.0, 8.0, 9.0]] * 3


def test_scene_of_a_frame_by_hand():
    doc = animated(
        ("objects[0].radius", [[1, 1.0], [5, 2.0]]),
        ("camera.position", [[3, [0, 1, 6]], [7, [4, 1, 2]]]),
        ("objects[0].transform", [[1, IDENTITY], [9, [[3, 0, 0, 8], [0, 1, 0, 0], [0, 0, 1, 0]]]]),
        ("materials.matte.diffuse", [[2, [0.5, 0.5, 0.5]], [4, [1, 0, 0.25]]]),
        ("lights[1].intensity", [[0, 0.25], [8, 0.75]]),
        ("background", [[1, [0, 0, 0]], [9, [1, 0.5, 0.25]]]),
    )
    scene = parse_scene(doc)
    f = scene_for_frame(scene, 2)
    assert f.objects[0].radius == 1.25
    assert f.camera.position == (0.0, 1.0, 6.0)  # clamped before the first key
    assert f.objects[0].transform[0] == (1.25, 0.0, 0.0, 1.0)  # element by element
    assert f.materials["matte"].diffuse == (0.5, 0.5, 0.5)
    assert f.lights[1].intensity == 0.375
    assert f.background == (0.125, 0.0625, 0.03125)
    f = scene_for_frame(scene, 9)
    assert f.objects[0].radius == 2.0  # clamped after the last key
    assert f.camera.position == (4.0, 1.0, 2.0)
    assert f.materials["matte"].diffuse == (1.0, 0.0, 0.25)
    assert f.frames is None and f.animate == []
    assert "frames" not in f.model_dump() and "animate" not in f.model_dump()
    assert scene.objects[0].radius == 1.0  # the document itself is untouched


def test_frame_numbers_follow_the_range():
    scene = parse_scene(base(frames={"start": 3, "end": 10, "step": 3}))
    assert frame_numbers(scene) == [3, 6, 9] and scene.frames.count == 3
    assert frame_numbers(parse_scene({k: v for k, v in base().items() if k != "frames"})) == []
    with pytest.raises(SceneError) as info:
        scene_for_frame(scene, 4)
    assert info.value.errors[0].path == "frames" and "frame 4" in str(info.value)


def test_a_mesh_keeps_its_arrays_and_only_its_transform_changes():
    moved = [[2, 0, 0, 1], [0, 2, 0, 0], [0, 0, 2, 0]]
    scene = parse_scene(animated(("objects[3].transform", [[1, IDENTITY], [9, moved]])))
    f = scene_for_frame(scene, 9)
    assert f.objects[3].arrays is scene.objects[3].arrays
    assert f.objects[3].transform == tuple(tuple(map(float, r)) for r in moved)
    assert f.objects[3].shape_key == scene.objects[3].shape_key


def test_an_override_holds_in_every_frame():
    doc = animated(("objects[0].radius", [[1, 1.0], [9, 2.0]]))
    scene = load_scene(doc, {"objects[0].radius": 0.5})
    assert scene.animate == []
    assert {scene_for_frame(scene, n).objects[0].radius for n in frame_numbers(scene)} == {0.5}


# ---------------------------------------------------------------------------
# Errors name the JSON path


@pytest.mark.parametrize(
    ("track", "path", "words"),
    [
        (("objects[0].radiu", [[1, 1]]), "animate[0].path", "center, radius, transform"),
        (("objects[9].radius", [[1, 1]]), "animate[0].path", "does not exist"),
        (("objects[00].radius", [[1, 1]]), "animate[0].path", "objects[0].radius"),
        (("objects[1].transform", [[1, IDENTITY]]), "animate[0].path", "a plane"),
        (("camera.width", [[1, 64]]), "animate[0].path", "position, look_at, up, fov_y"),
        (("render.max_depth", [[1, 2]]), "animate[0].path", "animatable field"),
        (("materials.gold.diffuse", [[1, [1, 1, 1]]]), "animate[0].path", "preset"),
        (("camera", [[1, 1]]), "animate[0].path", "camera.position"),
        (("objects[0].radius", [[1, 1], [1, 2]]), "animate[0].keys[1][0]", "sort the keys"),
        (("objects[0].radius", [[5, 1], [2, 2]]), "animate[0].keys[1][0]", "sort the keys"),
        (("objects[0].radius", [[1, 1], [2, [1, 1, 1]]]), "animate[0].keys[1][1]", "a number"),
        (("camera.position", [[1, 3]]), "animate[0].keys[0][1]", "a vec3"),
        (("objects[0].transform", [[1, [1, 2, 3]]]), "animate[0].keys[0][1]", "a transform"),
        (("objects[0].radius", [[1, "big"]]), "animate[0].keys[0][1]", "got a string"),
        (("objects[0].radius", [[1, True]]), "animate[0].keys[0][1]", "got a boolean"),
        (("objects[0].radius", [[1, [1, 2]]]), "animate[0].keys[0][1]", "2 items"),
        (("objects[0].radius", [[1.5, 1]]), "animate[0].keys[0][0]", "whole number"),
        (("objects[0].radius", []), "animate[0].keys", "at least 1"),
    ],
)
def test_each_bad_track_is_refused_at_its_path(track, path, words):
    errors = errors_of(animated(track))
    assert errors[0][0] == path, errors
    assert words in errors[0][1], errors


def test_a_path_animated_twice_is_refused():
    errors = errors_of(animated(("camera.fov_y", [[1, 30]]), ("camera.fov_y", [[1, 40]])))
    assert errors == [("animate[1].path", errors[0][1])] and "animate[0]" in errors[0][1]


@pytest.mark.parametrize(
    ("frames", "path"),
    [
        ({"start": 5, "end": 4}, "frames.end"),
        ({"start": 1, "end": 4, "step": 0}, "frames.step"),
        ({"start": -1, "end": 4}, "frames.start"),
        ({"start": 1}, "frames.end"),
        ({"start": 1, "end": 4, "speed": 2}, "frames.speed"),
    ],
)
def test_bad_frames_are_refused_at_their_path(frames, path):
    assert errors_of(base(frames=frames))[0][0] == path


def test_tracks_without_frames_are_refused():
    doc = animated(("camera.fov_y", [[1, 30]]))
    del doc["frames"]
    assert errors_of(doc) == [("animate", errors_of(doc)[0][1])]


def test_limits_on_frames_tracks_and_the_whole_animation():
    doc = base(frames={"start": 0, "end": 10_000})  # 10 001 frames
    assert errors_of(doc)[0][0] == "frames" and "max_frames" in errors_of(doc)[0][1]
    small = SceneLimits(max_animation_pixel_samples=40 * 30 * 8)
    errs = errors_of(base(), small)  # 9 frames of 40 × 30 at 1 spp
    assert errs[0][0] == "frames" and "max_animation_pixel_samples" in errs[0][1]
    tracks = [(f"objects[0].{f}", [[1, v]]) for f, v in (("radius", 1), ("center", [0, 0, 0]))]
    errs = errors_of(animated(*tracks), SceneLimits(max_tracks=1))
    assert errs == [("animate", errs[0][1])] and "max_tracks" in errs[0][1]


# ---------------------------------------------------------------------------
# Each frame is validated as a still scene


def test_a_radius_animated_through_zero_is_refused_naming_the_frame():
    # 1 → −1 over frames 1 … 5: frame 3 has radius 0.
    errors = errors_of(animated(("objects[0].radius", [[1, 1.0], [5, -1.0]])))
    assert errors == [("animate[0].keys", "frame 3: objects[0].radius: must be > 0")]


def test_key_values_may_be_invalid_where_no_frame_reaches_them():
    # The key at frame 19 is a negative radius, but frame 9 (the last) has 0.5.
    scene = parse_scene(animated(("objects[0].radius", [[1, 1.0], [17, 0.0], [19, -5.0]])))
    assert scene_for_frame(scene, 9).objects[0].radius == 0.5


@pytest.mark.parametrize(
    ("tracks", "frame", "field", "words"),
    [
        (
            [("objects[0].transform", [[1, IDENTITY], [5, [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0]]]])],  # fmt: skip
            3, "objects[0].transform", "must be invertible",
        ),
        (
            [("objects[3].transform", [[1, IDENTITY], [9, [[1, 0, 0, 0], [0, -7, 0, 0], [0, 0, 1, 0]]]])],  # fmt: skip
            2, "objects[3].transform", "must be invertible",
        ),
        (
            [("camera.position", [[1, [0, 1, 6]], [9, [0, -1, -6]]])],  # through the look_at at frame 5
            5, "camera.look_at", "must differ from camera.position",
        ),
        (
            [("camera.up", [[1, [0, 1, 0]], [9, [0, -1, -6]]])],  # parallel to the view at frame 9
            9, "camera.up", "must not be parallel",
        ),
        ([("camera.fov_y", [[1, 90], [9, 210]])], 7, "camera.fov_y", "< 180"),
        ([("lights[1].direction", [[1, [1, 1, 1]], [3, [-1, -1, -1]]])], 2, "lights[1].direction", "non-zero"),  # fmt: skip
        ([("objects[1].normal", [[7, [0, 1, 0]], [9, [0, -1, 0]]])], 8, "objects[1].normal", "non-zero"),  # fmt: skip
        ([("materials.matte.reflectivity", [[1, 0], [3, 2]])], 3, "materials.matte.reflectivity", "≤ 1"),  # fmt: skip
        ([("ambient_light", [[1, [1, 1, 1]], [3, [-1, 1, 1]]])], 3, "ambient_light[0]", "≥ 0"),
    ],
)  # fmt: skip
def test_a_frame_that_is_not_a_valid_scene_is_refused(tracks, frame, field, words):
    errors = errors_of(animated(*tracks))
    assert errors[0][0] == "animate[0].keys", errors
    assert errors[0][1].startswith(f"frame {frame}: {field}: "), errors
    assert words in errors[0][1], errors


def test_two_tracks_that_meet_are_refused_at_the_one_naming_the_field():
    # position and look_at each animated: they meet at frame 5.
    doc = animated(
        ("camera.look_at", [[1, [0, 0, 0]], [9, [0, 0, 4]]]),
        ("camera.position", [[1, [0, 0, 4]], [9, [0, 0, 0]]]),
    )
    assert errors_of(doc) == [
        ("animate[0].keys", "frame 5: camera.look_at: must differ from camera.position")
    ]


def _random_track(rng, path: str):
    """Two or three keys at random frames in 0 … 10, values from a small grid, so that
    zeros, coincident points and flat transforms happen exactly."""
    frames = sorted(rng.choice(11, size=int(rng.integers(2, 4)), replace=False).tolist())

    def value():
        if path.endswith("transform"):
            rows = [list(r) for r in IDENTITY]
            rows[int(rng.integers(3))] = [*rng.integers(-1, 2, 3).tolist(), 0]
            return rows
        if path.endswith(("radius", "fov_y", "reflectivity")):
            return float(rng.choice([-1, 0, 0.5, 1, 2, 90, 180, 200]))
        return rng.integers(-1, 2, 3).tolist()

    return path, [[f, value()] for f in frames]


POOL = [
    "objects[0].radius", "objects[0].transform", "objects[3].transform", "camera.position",
    "camera.look_at", "camera.up", "camera.fov_y", "lights[1].direction", "objects[1].normal",
    "materials.matte.reflectivity", "materials.matte.diffuse", "background",
]  # fmt: skip


def test_check_animation_agrees_with_scene_for_frame_frame_by_frame():
    """The screened whole-animation check reports, for each animated model, the error
    of the first frame whose scene cannot be built, word for word (random tracks,
    seeded)."""
    rng = np.random.default_rng(7)
    refused = 0
    for _ in range(150):
        paths = rng.choice(POOL, size=int(rng.integers(1, 4)), replace=False)
        doc = animated(*(_random_track(rng, str(p)) for p in paths), frames={"start": 0, "end": 10})  # fmt: skip
        scene = Scene.model_validate(doc)  # the tracks checked, the frames not yet
        first: dict[tuple, tuple] = {}  # {the model: its first bad frame's error}
        for n in frame_numbers(scene):
            try:
                scene_for_frame(scene, n)
            except SceneError as exc:
                for e in exc.errors:
                    track = scene.animate[int(e.path[len("animate[") :].split("]")[0])]
                    first.setdefault(resolve_path(scene, track.path).group, (e.path, e.message))
        try:
            check_animation(scene)
            found = {}
        except SceneError as exc:
            found = {e.path: e.message for e in exc.errors}
        assert found == dict(first.values()), doc["animate"]
        refused += bool(found)
    assert 30 < refused < 120  # both verdicts are well represented


@pytest.mark.parametrize(("z", "accepted"), [(1.5e-12, True), (0.5e-12, False)])
def test_a_frame_the_screen_flags_is_decided_by_the_model(z, accepted):
    """A ratio of 1.5e-12 is within twice the singularity tolerance: flagged by the
    whole-animation screen, accepted by the model; 0.5e-12 is refused."""
    flat = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 1, z, 0]]  # rows 2 and 3 nearly parallel
    doc = animated(("objects[0].transform", [[1, IDENTITY], [2, flat]]))
    if accepted:
        assert parse_scene(doc).frames.count == 9
    else:
        assert errors_of(doc)[0][1].startswith("frame 2: objects[0].transform: must be invertible")


def test_the_screens_cover_every_validator_of_the_animatable_models():
    """A new validator on an animatable model needs a screen in kernels/animation_check.py
    (else the whole-animation check could pass a frame the model refuses)."""
    from kernels import scene as models
    from kernels.animation_check import SCREENED

    for name, screened in SCREENED.items():
        decorators = getattr(models, name).__pydantic_decorators__
        found = set(decorators.model_validators) | set(decorators.field_validators)
        assert found == screened, name


def test_ten_thousand_frames_are_checked_fast():
    """Every frame of a 10 000-frame scene with five tracks (the budget is generous:
    the measured time is in docs/scene-format.md)."""
    import time

    doc = animated(
        ("camera.position", [[0, [0, 1, 6]], [5000, [4, 2, 6]], [9999, [0, 1, 6]]]),
        ("objects[0].radius", [[0, 0.5], [9999, 1.5]]),
        ("objects[0].center", [[0, [0, 0, 0]], [9999, [1, 2, 3]]]),
        (
            "objects[3].transform",
            [[0, IDENTITY], [9999, [[2, 0, 0, 1], [0, 2, 0, 0], [0, 0, 2, 0]]]],
        ),  # fmt: skip
        ("lights[0].intensity", [[0, 0.1], [9999, 1.0]]),
        frames={"start": 0, "end": 9999},
    )
    t0 = time.perf_counter()
    scene = parse_scene(doc)
    assert time.perf_counter() - t0 < 30
    assert scene.frames.count == 10_000


# ---------------------------------------------------------------------------
# The document and its schema


def test_the_example_is_valid_and_the_schema_agrees():
    doc = json.loads((EXAMPLES / "animation.json").read_text())
    valid, errors = verdicts(doc)
    assert valid and errors == []
    scene = parse_scene(doc)
    assert frame_numbers(scene) == list(range(1, 25))
    dumped = scene.model_dump(mode="json")
    assert dumped["frames"] == {"start": 1, "end": 24, "step": 1}
    assert parse_scene(dumped) == scene  # a dump round-trips, tracks included
    still = {k: v for k, v in doc.items() if k not in ("frames", "animate")}
    assert "frames" not in parse_scene(still).model_dump()


def test_every_animatable_field_can_be_animated():
    kinds = {"camera": "camera", "scene": None, "point": "lights[0]", "directional": "lights[1]",
             "material": "materials.matte", "sphere": "objects[0]", "plane": "objects[1]",
             "triangle": "objects[2]", "mesh": "objects[3]"}  # fmt: skip
    still = parse_scene(base())
    for kind, fields in animatable_fields().items():
        for field in fields:
            path = field if kinds[kind] is None else f"{kinds[kind]}.{field}"
            value = _current(still, path)
            scene = parse_scene(animated((path, [[1, value], [9, value]])))
            want = parse_scene(_still_of_frame(base(), {path: value}))
            assert scene_for_frame(scene, 5) == want, path


def _current(scene, path: str):
    """The field's value in ``scene`` as JSON (a missing transform: the identity)."""
    from brass.scene import parse_path

    node = scene.model_dump(mode="json")
    for step in parse_path(path):
        node = node.get(step) if isinstance(node, dict) else node[step]
    return node if node is not None else IDENTITY


# ---------------------------------------------------------------------------
# Rendering a frame


def _still_of_frame(doc: dict, values: dict) -> dict:
    """The document of one frame written out by hand: the values set, no animation."""
    from brass.scene import set_path

    still = copy.deepcopy({k: v for k, v in doc.items() if k not in ("frames", "animate")})
    for path, value in values.items():
        set_path(still, path, value)
    return still


def test_a_rendered_frame_equals_the_equivalent_still_scene_bit_for_bit(renderer):
    scale = [[1.5, 0, 0, 0], [0, 0.5, 0, 0], [0, 0, 1, -1]]
    doc = animated(
        ("objects[0].center", [[1, [0, 0, 0]], [5, [1, 0.5, 0]]]),
        ("objects[3].transform", [[1, IDENTITY], [5, scale]]),
        ("camera.fov_y", [[1, 45], [5, 35]]),
        render={"shadows": True, "max_depth": 1, "samples_per_pixel": 4},
    )
    frame = scene_for_frame(parse_scene(doc), 3)  # halfway: every value exact in binary
    still = parse_scene(_still_of_frame(doc, {
        "objects[0].center": [0.5, 0.25, 0],
        "objects[3].transform": [[1.25, 0, 0, 0], [0, 0.75, 0, 0], [0, 0, 1, -0.5]],
        "camera.fov_y": 40,
    }))  # fmt: skip
    assert frame == still
    a, b = renderer.render(frame).image, renderer.render(still).image
    assert np.array_equal(a, b)
    assert not np.array_equal(a, renderer.render(scene_for_frame(parse_scene(doc), 1)).image)


@pytest.mark.parametrize("precision", ["fp32", "fp64"])
def test_the_reference_of_a_frame_matches_the_kernel(renderer, accuracy_report, precision):
    doc = json.loads((EXAMPLES / "animation.json").read_text())
    doc["camera"].update(width=96, height=54)
    doc["render"]["precision"] = precision
    frame = scene_for_frame(parse_scene(doc), 12)
    image = renderer.render(frame).image
    ref = render_reference(frame)
    err = np.abs(image.astype(np.float64) - ref).max(axis=2)
    beyond = float((err > 2 * LSB).mean())
    nans = int((~np.isfinite(image)).sum())
    accuracy_report("animation.json frame 12", precision, float(err.max()), beyond, 0.0, nans)
    assert_close(frame, err, beyond, nans)


# ---------------------------------------------------------------------------
# At submit


def test_submit_refuses_a_bad_frame_with_a_422_naming_it(tmp_path):
    """The real app on a SQLite file (no workers): POST /v1/jobs parses with the
    service's limits, so a bad frame or too many frames is a 422 at its path."""
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings

    app = create_app(Settings(data_dir=tmp_path, max_frames=20))
    with TestClient(app, base_url="http://localhost") as client:
        good = animated(("objects[0].radius", [[1, 1.0], [9, 2.0]]))
        assert client.post("/v1/jobs", json=good).status_code == 202
        bad = animated(("objects[0].radius", [[1, 1.0], [5, -1.0]]))
        answer = client.post("/v1/jobs", json=bad)
        assert answer.status_code == 422
        errors = answer.json()["errors"]
        assert errors[0]["path"] == "animate[0].keys" and "frame 3" in errors[0]["message"]
        answer = client.post("/v1/jobs", json=base(frames={"start": 1, "end": 21}))
        assert answer.status_code == 422 and answer.json()["errors"][0]["path"] == "frames"
    app.state.store.close()
