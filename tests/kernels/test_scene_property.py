"""Property tests of the scene parser: whatever a client sends, the answer is a parsed
scene or a list of named field errors, never a crash.

* ``parse_scene`` on any JSON value (and on perturbed valid scenes) returns a ``Scene``
  or raises ``SceneError`` with at least one error; nothing else escapes.
* The JSON schema agrees: what the parser takes the schema takes, and what the schema
  takes the parser refuses only for rules a schema cannot state.
* Through the real app (FastAPI's TestClient on ``create_app``, a SQLite file in a temp
  directory, no workers): ``POST /v1/jobs`` answers 202, or a 4xx problem+json whose
  ``status`` is the answer's; never 5xx.

Hypothesis runs derandomized (the same cases every run) with a bounded example count.
"""

from __future__ import annotations

import copy
import json

import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from kernels.scene import Scene, SceneError, parse_scene
from tests.conftest import EXAMPLES
from tests.kernels.schema_check import schema_only_errors, verdicts

VALID = [json.loads(p.read_text()) for p in sorted(EXAMPLES.glob("*.json"))]
EXAMPLES_RUN = 300
PROPERTY = settings(
    max_examples=EXAMPLES_RUN,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

KEYS = [
    "version", "camera", "lights", "materials", "objects", "render", "output", "position",
    "look_at", "width", "height", "fov_y", "type", "center", "radius", "material",
    "samples_per_pixel", "max_depth", "vertices", "faces", "normal", "point", "format",
]  # fmt: skip

# Scalars a JSON document can hold, the edges included (huge integers, subnormals,
# ±1e308, and the non-standard NaN/Infinity that Python's json writes and reads).
SCALARS = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats()
    | st.sampled_from([0, -0.0, 1e308, -1e308, 5e-324, 2**53 + 1, 1e400])
    | st.text(max_size=20)
    | st.sampled_from(["sphere", "plane", "triangle", "mesh", "point", "png", "fp64", "1"])
)
JSON = st.recursive(
    SCALARS,
    lambda inner: (
        st.lists(inner, max_size=5)
        | st.dictionaries(st.text(max_size=12) | st.sampled_from(KEYS), inner, max_size=5)
    ),
    max_leaves=30,
)


def _paths(doc, prefix=()):
    """Every path into ``doc`` (dict keys and list indices), the root included."""
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, (*prefix, i))


@st.composite
def perturbed_scene(draw):
    """A valid example with one to three of its values replaced, dropped, added to or
    (numbers) scaled: mostly near misses, some still valid."""
    doc = copy.deepcopy(draw(st.sampled_from(VALID)))
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(list(_paths(doc))[1:]))
        parent = doc
        for part in path[:-1]:
            parent = parent[part]
        value = parent[path[-1]]
        number = isinstance(value, int | float) and not isinstance(value, bool)
        action = draw(st.sampled_from(["scale"] * 3 * number + ["replace", "drop", "add"]))
        if action == "scale":
            parent[path[-1]] = value * draw(st.sampled_from([0, -1, 0.5, 2, 10, 1e6, 1e-6]))
        elif action == "replace":
            parent[path[-1]] = draw(JSON)
        elif action == "drop":
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent[draw(st.sampled_from(KEYS) | st.text(max_size=8))] = draw(JSON)
        else:
            parent.append(draw(JSON))
        if not isinstance(doc, dict):
            break
    return doc


ANY_DOCUMENT = JSON | perturbed_scene()


def _check_parse(doc) -> None:
    try:
        scene = parse_scene(doc)
    except SceneError as exc:
        assert exc.errors, "a SceneError must name at least one field"
        for error in exc.errors:
            assert error.message, error
    else:
        assert isinstance(scene, Scene)


@PROPERTY
@given(doc=ANY_DOCUMENT)
def test_parse_scene_returns_a_scene_or_named_errors(doc):
    _check_parse(doc)


@PROPERTY
@given(doc=ANY_DOCUMENT)
def test_parse_scene_of_the_json_text_returns_a_scene_or_named_errors(doc):
    _check_parse(json.dumps(doc).encode())


@PROPERTY
@given(doc=ANY_DOCUMENT)
def test_the_json_schema_and_the_parser_agree(doc):
    """A scene the parser takes is valid by the schema; one the schema takes is refused
    only for rules no JSON Schema states (``brass schema`` and the API's document)."""
    try:
        json.dumps(doc, allow_nan=False)
    except ValueError:
        assume(False)  # NaN and Infinity are not JSON: the body is refused before either
    valid, errors = verdicts(doc)
    event("schema-valid" if valid else "schema-invalid")
    if not errors:
        assert valid, "the parser accepted a document the schema refuses"
    elif valid:
        assert not schema_only_errors(errors), errors


@pytest.fixture(scope="module")
def app_client(tmp_path_factory):
    """The real app on a SQLite file, no workers (submitted jobs stay queued)."""
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings

    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("property"), max_queue=10**6))
    with TestClient(app, raise_server_exceptions=False) as client:
        yield client
    app.state.store.close()


@PROPERTY
@given(doc=ANY_DOCUMENT)
def test_submit_answers_202_or_a_problem_4xx(app_client, doc):
    body = json.dumps(doc).encode()
    r = app_client.post("/v1/jobs", content=body, headers={"Content-Type": "application/json"})
    event(f"answered {r.status_code}")
    assert r.status_code < 500, (r.status_code, r.text[:500], body[:500])
    if r.status_code == 202:
        assert r.json()["status"] == "queued"
        return
    assert 400 <= r.status_code < 500, r.status_code
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    problem = r.json()
    assert problem["status"] == r.status_code and problem["title"], problem
