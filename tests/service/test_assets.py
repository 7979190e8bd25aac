"""``/v1/assets`` (api.md Revision 2) and scenes that name assets: the in-process app
on SQLite and PostgreSQL, then real servers, workers and the ``brass`` client."""

from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pytest

from kernels.meshio import read_mesh
from tests.service.conftest import EXAMPLES, JSON, example, wait_job

MESHES = EXAMPLES / "meshes"
PLY = (MESHES / "icosphere.ply").read_bytes()
GLB = (MESHES / "knot.glb").read_bytes()


def sha(data: bytes) -> str:
    return "sha256:" + hashlib.sha256(data).hexdigest()


@pytest.fixture(params=["sqlite", "postgresql"])
def assets_api(request):
    """The app on a SQLite file, or on PostgreSQL (a fresh schema; asked for before
    ``make_api``, which clears the BRASS_ variables)."""
    url = request.getfixturevalue("pg_schema_url") if request.param == "postgresql" else None
    make_api = request.getfixturevalue("make_api")
    return make_api(max_asset_bytes=1 << 20, **({"database_url": url} if url else {}))


def test_upload_then_head_and_get(assets_api):
    r = assets_api.post("/v1/assets", content=PLY, headers={"Content-Type": "model/ply"})
    assert r.status_code == 201, r.text
    body = r.json()
    assert body == {"id": sha(PLY), "format": "ply", "size": len(PLY), **read_mesh(PLY).summary()}
    assert r.headers["location"] == f"/v1/assets/{sha(PLY)}"
    assert assets_api.head(f"/v1/assets/{sha(PLY)}").status_code == 200
    assert assets_api.get(f"/v1/assets/{sha(PLY)}").json() == body
    again = assets_api.post(
        "/v1/assets", content=PLY, headers={"Content-Type": "application/octet-stream"}
    )
    assert again.status_code == 200 and again.json() == body
    glb = assets_api.post(
        "/v1/assets?format=glb", content=GLB, headers={"Content-Type": "application/octet-stream"}
    )
    assert glb.status_code == 201 and glb.json()["format"] == "glb"


def test_unknown_and_malformed_ids_are_404(assets_api):
    for asset_id in ("sha256:" + "0" * 64, "sha256:nothex", "md5:abc", "sha256:..x"):
        assert assets_api.head(f"/v1/assets/{asset_id}").status_code == 404
        r = assets_api.get(f"/v1/assets/{asset_id}")
        assert r.status_code == 404 and r.json()["type"].endswith("asset-not-found"), r.text


def test_size_limit_413_declared_and_while_reading(assets_api):
    big = PLY + b"\n" * (1 << 20)
    r = assets_api.post("/v1/assets", content=big, headers={"Content-Type": "model/ply"})
    assert r.status_code == 413 and "max_asset_bytes" in r.json()["detail"]

    def chunks():  # no Content-Length: the limit is met while the body arrives
        for i in range(0, len(big), 64 << 10):
            yield big[i : i + 64 << 10]

    r = assets_api.post("/v1/assets", content=chunks(), headers={"Content-Type": "model/ply"})
    assert r.status_code == 413, r.text
    assert assets_api.head(f"/v1/assets/{sha(big)}").status_code == 404


@pytest.mark.parametrize(
    "data, media, problem",
    [
        (b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n", "model/ply", "PLY"),
        (b"v 0 0 0\nf 1 2 3\n", "model/obj", "OBJ"),
        (PLY, "model/gltf-binary", "declared glb but its bytes are ply"),
        (b"", "model/obj", "empty"),
    ],
)
def test_a_bad_mesh_is_422_and_not_stored(assets_api, data, media, problem):
    r = assets_api.post("/v1/assets", content=data, headers={"Content-Type": media})
    assert r.status_code == 422, r.text
    assert problem in r.json()["detail"] and r.json()["errors"][0]["path"] == "body"
    assert assets_api.head(f"/v1/assets/{sha(data)}").status_code == 404


def test_media_type_and_format_are_checked(assets_api):
    r = assets_api.post("/v1/assets", content=PLY, headers={"Content-Type": "text/plain"})
    assert r.status_code == 415 and "model/ply" in r.json()["detail"]
    r = assets_api.post("/v1/assets?format=obj", content=PLY, headers={"Content-Type": "model/ply"})
    assert r.status_code == 422 and r.json()["errors"][0]["path"] == "query.format"


def _mesh_scene(*meshes: dict) -> dict:
    doc = example("spheres-floor.json", 32, 24)
    doc["objects"] += [{"type": "mesh", "material": "brass", **m} for m in meshes]
    return doc


def test_submit_checks_assets(assets_api):
    info = assets_api.post("/v1/assets", content=PLY, headers={"Content-Type": "model/ply"}).json()
    doc = _mesh_scene({"asset": info["id"]})
    n = len(doc["objects"])
    assert assets_api.post("/v1/jobs", json=doc).status_code == 202
    missing = "sha256:" + "2" * 64
    r = assets_api.post("/v1/jobs", json=_mesh_scene({"asset": info["id"]}, {"asset": missing}))
    assert r.status_code == 422
    errors = {e["path"]: e["message"] for e in r.json()["errors"]}
    assert list(errors) == [f"objects[{n}].asset"] and missing in errors[f"objects[{n}].asset"]
    r = assets_api.post("/v1/jobs", json=_mesh_scene({"file": "meshes/icosphere.ply"}))
    assert r.status_code == 422
    assert r.json()["errors"][0]["path"] == f"objects[{n - 1}].file"
    assert "POST /v1/assets" in r.json()["errors"][0]["message"]


def test_primitive_limit_counts_asset_faces(make_api):
    triangles = read_mesh(PLY).summary()["triangles"]
    doc = _mesh_scene()
    api = make_api(max_primitives=len(doc["objects"]) + triangles)  # exactly one shape
    asset = api.post("/v1/assets", content=PLY, headers={"Content-Type": "model/ply"}).json()["id"]
    r = api.post("/v1/jobs", json=_mesh_scene({"asset": asset}, {"asset": asset}))
    assert r.status_code == 202, r.text  # one shape: its faces count once
    r = api.post(
        "/v1/jobs",
        json=_mesh_scene({"asset": asset}, {"type": "sphere", "center": [0, 0, 0], "radius": 1}),
    )
    assert r.status_code == 422 and "max_primitives" in r.text


# --- real servers, workers and the brass client


def _brass(*args, cwd=None):
    from tests.service.test_cli_render import brass

    res = brass(*args, cwd=cwd)
    assert res.returncode == 0, res.stdout + res.stderr
    return res


def _pixels(path):
    from kernels.image import read_image

    return read_image(path, "png")[0]


def _scene_dir(tmp_path):
    """examples/meshes.json, shrunk, with its meshes beside it."""
    folder = tmp_path / "scene"
    shutil.copytree(MESHES, folder / "meshes")
    doc = example("meshes.json", 96, 60)
    (folder / "meshes.json").write_text(json.dumps(doc))
    return folder / "meshes.json"


def _submit_matches_render(tmp_path, server_url):
    scene = _scene_dir(tmp_path)
    local, remote = tmp_path / "local.png", tmp_path / "remote.png"
    _brass("render", str(scene), "-o", str(local))
    _brass("submit", str(scene), "--wait", "-o", str(remote), "--server", server_url)
    a, b = _pixels(local), _pixels(remote)
    assert a.shape == b.shape == (60, 96, 3)
    assert np.abs(a.astype(np.int32) - b.astype(np.int32)).max() <= 1  # 1/255
    return scene


@pytest.mark.slow
def test_brass_submit_renders_what_brass_render_does(tmp_path, start_server):
    server = start_server(tmp_path / "data", workers=1)
    scene = _submit_matches_render(tmp_path, server.url)
    with server.client() as http:
        for name in ("icosphere.ply", "prism.obj", "knot.glb"):
            data = (scene.parent / "meshes" / name).read_bytes()
            assert http.head(f"/v1/assets/{sha(data)}").status_code == 200
    # A second submit finds every file on the server (HEAD) and uploads none.
    from brass.client import Client

    with Client(server.url, "") as client:
        posted = []
        client._http.event_hooks["request"].append(
            lambda req: posted.append(req.url.path) if req.method == "POST" else None
        )
        job = client.submit(scene).wait(timeout=120)
    assert job.status == "succeeded" and posted == ["/v1/jobs"]


@pytest.mark.slow
def test_postgres_worker_fetches_assets_from_the_database(
    tmp_path, start_server, start_worker, pg_schema_url
):
    """The API and the worker have different data dirs (different hosts): the worker
    can only get the asset's bytes from the database."""
    api = start_server(tmp_path / "api", workers=0, args=("--database", pg_schema_url))
    worker = start_worker(pg_schema_url, tmp_path / "render")
    _submit_matches_render(tmp_path, api.url)
    cached = list((tmp_path / "render" / "asset-cache").glob("*/*"))
    assert len([p for p in cached if p.suffix != ".json"]) == 3, worker.output()[-2000:]


@pytest.mark.slow
def test_a_job_on_a_real_worker_renders_an_uploaded_asset(server, http):
    r = http.post("/v1/assets", content=GLB, headers={"Content-Type": "model/gltf-binary"})
    assert r.status_code in (200, 201), r.text
    job = http.post("/v1/jobs", json=_mesh_scene({"asset": r.json()["id"]}), headers=JSON)
    assert job.status_code == 202, job.text
    done = wait_job(http, job.json()["id"], timeout=120)
    assert done["status"] == "succeeded", done


def test_brass_submit_names_a_missing_mesh_file(tmp_path):
    from tests.service.test_cli_render import brass

    scene = _scene_dir(tmp_path)
    (scene.parent / "meshes" / "prism.obj").unlink()
    res = brass("submit", str(scene), "--server", "http://127.0.0.1:9")
    assert res.returncode == 2 and "prism.obj" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr


def test_assets_need_the_token_as_jobs_do(make_api):
    api = make_api(token="t" * 43)
    r = api.post("/v1/assets", content=PLY, headers={"Content-Type": "model/ply"})
    assert r.status_code == 401
    assert api.head(f"/v1/assets/{sha(PLY)}").status_code == 401
    auth = {"Authorization": "Bearer " + "t" * 43}
    r = api.post("/v1/assets", content=PLY, headers={"Content-Type": "model/ply", **auth})
    assert r.status_code == 201 and api.head(r.headers["location"], headers=auth).status_code == 200
