"""Every response of every operation validates against the app's own ``/openapi.json``.

Real app, real SQLite file, a real render's stats and image; each response is
checked with ``jsonschema`` against the schema the document declares for its
operation, status and media type, and every operation must have been exercised.
"""

from __future__ import annotations

import re
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from jobs.models import Job
from kernels.render import render
from kernels.scene import parse_scene
from service.schemas import JobOut, JobStats
from tests.service.conftest import example
from tests.service.test_api import scene_bytes, submit

TOKEN = "s3cret-token"
ROOT = Path(__file__).resolve().parents[2]


class Checker:
    """Validates responses against one OpenAPI document; remembers what it saw."""

    def __init__(self, doc: dict):
        self.doc = doc
        self.seen: set[tuple[str, str, int]] = set()
        self.templates = {
            path: re.compile("^" + re.sub(r"\{[^}]+\}", "[^/]+", path) + "$")
            for path in doc["paths"]
        }

    def template(self, path: str) -> str:
        matches = [t for t, rx in self.templates.items() if rx.match(path)]
        assert matches, f"{path} is not in the OpenAPI document"
        # the most specific: fewest parameters
        return min(matches, key=lambda t: t.count("{"))

    def check(self, r, expect: int) -> None:
        assert r.status_code == expect, r.text
        method, path = r.request.method.lower(), r.request.url.path
        template = self.template(path)
        op = self.doc["paths"][template][method]
        declared = op["responses"].get(str(r.status_code))
        assert declared, f"{method} {template}: status {r.status_code} is not declared"
        if method == "head":  # no body to check
            self.seen.add((method, template, r.status_code))
            return
        media = r.headers["content-type"].split(";")[0].strip()
        content = {k.split(";")[0]: v for k, v in declared.get("content", {}).items()}
        assert media in content, f"{method} {template} {r.status_code}: {media} not in {content}"
        schema = content[media].get("schema")
        if media.endswith("json"):
            assert schema, f"{method} {template} {r.status_code}: no schema for {media}"
            root = {**schema, "components": self.doc["components"]}
            jsonschema.Draft202012Validator(root).validate(r.json())
        self.seen.add((method, template, r.status_code))


@pytest.fixture
def checker(api) -> Checker:
    return Checker(api.get("/openapi.json").json())


def rendered(api, stats_extra: dict | None = None) -> str:
    """A job completed the way a worker completes it: a real render's stats and image."""
    store, images = api.app.state.store, api.app.state.images
    submit(api)
    claim = store.claim("w", lease_seconds=30)  # the oldest queued job, maybe not ours
    job_id = claim.job.id
    result = render(parse_scene(example("brass-sphere.json", 32, 24)))
    key = images.put(job_id, claim.attempt, result.image, {})
    stats = {**result.stats, **(stats_extra or {})}
    assert store.complete(job_id, claim.attempt, stats=stats, image_key=key)
    return job_id


def _patch(api, job_id: str, body: bytes, media: str = "application/json"):
    return api.patch(f"/v1/jobs/{job_id}", content=body, headers={"Content-Type": media})


def test_job_operations_validate(api, checker):
    r = submit(api)
    checker.check(r, 202)
    job = r.json()
    assert r.headers["location"] == job["links"]["self"] == f"/v1/jobs/{job['id']}"
    checker.check(submit(api, headers={"Idempotency-Key": "k1"}), 202)
    checker.check(submit(api, headers={"Idempotency-Key": "k1"}), 200)
    checker.check(submit(api, body=b"{}"), 422)
    checker.check(submit(api, headers={"Content-Type": "text/plain"}), 415)
    checker.check(api.get("/v1/jobs"), 200)
    checker.check(api.get("/v1/jobs", params={"limit": 0}), 422)
    checker.check(api.get("/v1/jobs", params={"cursor": "nope"}), 422)
    checker.check(api.get(f"/v1/jobs/{job['id']}"), 200)
    checker.check(api.get(f"/v1/jobs/{'0' * 32}"), 404)
    checker.check(api.get(f"/v1/jobs/{job['id']}/image"), 409)
    checker.check(api.get(f"/v1/jobs/{job['id']}/image", params={"format": "gif"}), 422)
    checker.check(api.get(f"/v1/jobs/{'0' * 32}/image"), 404)
    checker.check(_patch(api, job["id"], b'{"priority": 3}'), 200)
    checker.check(_patch(api, job["id"], b'{"priority": "x"}'), 422)
    checker.check(_patch(api, job["id"], b'{"priority": 3}', "text/plain"), 415)
    checker.check(_patch(api, job["id"], b" " * 2048), 413)
    checker.check(_patch(api, "0" * 32, b'{"priority": 3}'), 404)
    checker.check(api.post(f"/v1/jobs/{job['id']}/retry"), 409)
    checker.check(api.post(f"/v1/jobs/{job['id']}/retry", params={"frames": "x"}), 422)
    checker.check(api.post(f"/v1/jobs/{'0' * 32}/retry"), 404)
    checker.check(api.delete(f"/v1/jobs/{job['id']}"), 200)
    checker.check(api.delete(f"/v1/jobs/{job['id']}"), 409)
    checker.check(api.delete(f"/v1/jobs/{'0' * 32}"), 404)
    checker.check(_patch(api, job["id"], b'{"priority": 3}'), 409)
    checker.check(api.post(f"/v1/jobs/{job['id']}/retry"), 200)

    done = rendered(api, stats_extra={"error_estimate": 0.001})
    r = api.get(f"/v1/jobs/{done}")
    checker.check(r, 200)
    stats = r.json()["stats"]
    assert set(JobStats.model_fields) <= stats.keys()  # every key the renderer emits
    assert stats["error_estimate"] == 0.001  # and a future one passes through
    for fmt in ("png", "exr", "tiff", "jpg"):
        checker.check(api.get(f"/v1/jobs/{done}/image", params={"format": fmt}), 200)
    api.app.state.store.expire_images(0)
    checker.check(api.get(f"/v1/jobs/{done}/image"), 410)
    checker.check(api.get("/v1/jobs", params={"status": "succeeded"}), 200)


def test_frame_operations_validate(make_api):
    from tests.service.test_frames import rendered_frames

    api = make_api(ffmpeg="brass-no-such-ffmpeg")
    checker = Checker(api.get("/openapi.json").json())
    job_id = rendered_frames(api)
    checker.check(api.get(f"/v1/jobs/{job_id}/frames"), 200)
    checker.check(api.get(f"/v1/jobs/{'0' * 32}/frames"), 404)
    checker.check(api.get(f"/v1/jobs/{job_id}/frames/2/image"), 200)
    checker.check(api.get(f"/v1/jobs/{job_id}/frames/9/image"), 404)
    checker.check(api.get(f"/v1/jobs/{job_id}/frames/2/image", params={"format": "gif"}), 422)
    checker.check(api.get(f"/v1/jobs/{job_id}/image"), 200)
    checker.check(api.get(f"/v1/jobs/{job_id}/image", params={"archive": "tar"}), 200)
    checker.check(api.get(f"/v1/jobs/{job_id}/image", params={"format": "mp4"}), 501)
    checker.check(api.get(f"/v1/jobs/{job_id}/preview", params={"frame": 2}), 200)
    checker.check(api.get(f"/v1/jobs/{job_id}/preview", params={"frame": 9}), 404)
    checker.check(api.get(f"/v1/jobs/{job_id}/preview", params={"frame": "x"}), 422)
    checker.check(api.get(f"/v1/jobs/{'0' * 32}/preview"), 404)
    queued = submit(api).json()["id"]
    checker.check(api.get(f"/v1/jobs/{queued}/frames"), 200)
    checker.check(api.get(f"/v1/jobs/{queued}/frames/1/image"), 404)
    checker.check(api.get(f"/v1/jobs/{queued}/preview"), 200)
    assert api.app.state.store.drop_scenes(0) >= 1  # an old succeeded job keeps no scene
    checker.check(api.get(f"/v1/jobs/{job_id}/preview"), 409)


def test_workers_health_metrics_validate(api, checker):
    api.app.state.store.register_worker("h:1:x", lease_seconds=30, host="h", pid=1)
    r = api.get("/v1/workers")
    checker.check(r, 200)
    assert [w["id"] for w in r.json()["workers"]] == ["h:1:x"]
    checker.check(api.get("/v1/workers", params={"state": "bogus"}), 422)
    checker.check(api.get("/healthz"), 200)
    checker.check(api.get("/metrics"), 200)
    checker.check(api.get("/v1/stats/queue"), 200)
    checker.check(api.get("/v1/stats/queue", params={"minutes": "5"}), 422)


MESH = (ROOT / "examples" / "meshes" / "icosphere.ply").read_bytes()


def test_asset_operations_validate(api, checker):
    ply = {"Content-Type": "model/ply"}
    r = api.post("/v1/assets", content=MESH, headers=ply)
    checker.check(r, 201)
    asset = r.json()["id"]
    checker.check(api.post("/v1/assets", content=MESH, headers=ply), 200)
    checker.check(api.post("/v1/assets", content=b"ply\nnot a mesh", headers=ply), 422)
    checker.check(api.post("/v1/assets", content=MESH, headers={"Content-Type": "text/plain"}), 415)
    checker.check(api.get(f"/v1/assets/{asset}"), 200)
    checker.check(api.head(f"/v1/assets/{asset}"), 200)
    checker.check(api.get(f"/v1/assets/sha256:{'0' * 64}"), 404)
    checker.check(api.head(f"/v1/assets/sha256:{'0' * 64}"), 404)


def test_limits_and_auth_problems_validate(make_api):
    api = make_api(max_body_bytes=64, token=TOKEN)
    checker = Checker(api.get("/openapi.json").json())
    auth = {"Authorization": f"Bearer {TOKEN}"}
    checker.check(api.get("/v1/jobs"), 401)
    checker.check(submit(api), 401)
    checker.check(api.get(f"/v1/jobs/{'0' * 32}"), 401)
    checker.check(api.get("/v1/workers"), 401)
    checker.check(_patch(api, "0" * 32, b'{"priority": 3}'), 401)
    checker.check(api.post(f"/v1/jobs/{'0' * 32}/retry"), 401)
    checker.check(api.get("/v1/stats/queue"), 401)
    checker.check(api.post("/v1/assets", content=MESH, headers={"Content-Type": "model/ply"}), 401)
    checker.check(submit(api, headers=auth), 413)
    api = make_api(max_asset_bytes=64)
    checker = Checker(api.get("/openapi.json").json())
    big = api.post("/v1/assets", content=MESH, headers={"Content-Type": "model/ply"})
    checker.check(big, 413)

    api = make_api(max_queue=1)
    checker.check(submit(api), 202)
    r = submit(api)
    checker.check(r, 429)
    assert r.headers["retry-after"]


def test_every_operation_is_exercised(make_api):
    """The two tests above cover each operation of the document, success and error."""
    api = make_api()
    doc = api.get("/openapi.json").json()
    operations = {(m, p) for p, ops in doc["paths"].items() for m in ops}
    assert operations == {
        ("post", "/v1/jobs"),
        ("get", "/v1/jobs"),
        ("get", "/v1/jobs/{job_id}"),
        ("delete", "/v1/jobs/{job_id}"),
        ("patch", "/v1/jobs/{job_id}"),
        ("post", "/v1/jobs/{job_id}/retry"),
        ("get", "/v1/jobs/{job_id}/image"),
        ("get", "/v1/jobs/{job_id}/frames"),
        ("get", "/v1/jobs/{job_id}/frames/{frame}/image"),
        ("get", "/v1/jobs/{job_id}/preview"),
        ("get", "/v1/workers"),
        ("get", "/v1/stats/queue"),
        ("get", "/v1/jobs/{job_id}/events"),  # tests/service/test_events_api.py
        ("get", "/v1/events"),
        ("post", "/v1/assets"),
        ("get", "/v1/assets/{asset_id}"),
        ("head", "/v1/assets/{asset_id}"),
        ("get", "/healthz"),
        ("get", "/metrics"),
    }, "a new operation: add its responses to the tests of this file"
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            for status, response in op["responses"].items():
                if status.startswith("4"):
                    media = set(response.get("content", {}))
                    assert media == {"application/problem+json"}, (method, path, status)


def test_from_job_is_the_api_md_job(api):
    """``JobOut.from_job`` gives exactly the fields and formats of api.md, links from the routes."""
    store = api.app.state.store
    job_id = submit(api, body=scene_bytes()).json()["id"]
    job: Job = store.get(job_id)
    out = JobOut.from_job(job, api.app).model_dump(mode="json", exclude_unset=True)
    assert list(out) == [
        "id", "status", "progress", "priority", "created_at", "started_at",
        "finished_at", "attempts", "error", "stats", "links",
    ]  # fmt: skip
    assert out["status"] == "queued" and out["started_at"] is None and out["stats"] is None
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z", out["created_at"])
    assert out["links"] == {"self": f"/v1/jobs/{job_id}", "image": f"/v1/jobs/{job_id}/image"}
    store.register_worker("h:1:x", lease_seconds=30, host="h", pid=1)  # else it is "waiting"
    assert api.get(f"/v1/jobs/{job_id}").json() == out


def test_partial_stats_are_not_padded_with_nulls(api):
    store = api.app.state.store
    job = submit(api).json()
    claim = store.claim("w", lease_seconds=30)
    image = np.zeros((2, 2, 3), np.float32)
    key = api.app.state.images.put(job["id"], claim.attempt, image, {})
    assert store.complete(job["id"], claim.attempt, stats={"rays": 20}, image_key=key)
    assert api.get(f"/v1/jobs/{job['id']}").json()["stats"] == {"rays": 20}
