"""Farm controls over HTTP: ``PATCH /v1/jobs/{id}`` and ``POST /v1/jobs/{id}/retry``
in every state, names, labels and tags at submit, the list's filters, a job's
``waiting``; the in-process app on SQLite and PostgreSQL, then a real ``brass serve``
with a tagged worker driven by the CLI."""

from __future__ import annotations

import json
import time

import pytest

from tests.service.conftest import launch, wait_job
from tests.service.test_api import assert_problem, submit
from tests.service.test_cli_render import brass, small_scene

JSON = {"Content-Type": "application/json"}
UNKNOWN = "0" * 32


@pytest.fixture(params=["sqlite", "postgresql"])
def farm_api(request):
    """The app (no workers) on a SQLite file or a fresh PostgreSQL schema (its URL read
    before make_api clears the BRASS_* variables)."""
    if request.param == "postgresql":
        url = request.getfixturevalue("pg_schema_url")
        return request.getfixturevalue("make_api")(database_url=url)
    return request.getfixturevalue("make_api")()


def _in_state(api, state: str, **params) -> str:
    """A job's id, brought to ``state`` as a worker and the API would."""
    job_id = submit(api, **params).json()["id"]
    if state == "queued":
        return job_id
    store = api.app.state.store
    claim = store.claim("w", lease_seconds=30)
    assert claim.job.id == job_id
    if state == "succeeded":
        assert store.complete(job_id, claim.attempt, stats={"rays": 1}, image_key=None)
    elif state == "failed":
        assert store.fail(job_id, claim.attempt, error="render failed: boom")
    elif state == "cancelled":
        assert api.delete(f"/v1/jobs/{job_id}").status_code == 200
    return job_id


def patch(api, job_id: str, body, headers=JSON):
    content = body if isinstance(body, bytes) else json.dumps(body).encode()
    return api.patch(f"/v1/jobs/{job_id}", content=content, headers=headers)


# -- PATCH ----------------------------------------------------------------------


@pytest.mark.parametrize("state", ["queued", "running"])
def test_patch_priority_of_a_queued_or_running_job(farm_api, state):
    job_id = _in_state(farm_api, state)
    r = patch(farm_api, job_id, {"priority": -40})
    assert r.status_code == 200, r.text
    assert (r.json()["priority"], r.json()["status"]) == (-40, state)
    assert patch(farm_api, job_id, {"priority": -40}).json() == r.json()  # idempotent
    assert farm_api.get(f"/v1/jobs/{job_id}").json()["priority"] == -40


@pytest.mark.parametrize("state", ["succeeded", "failed", "cancelled"])
def test_patch_of_a_finished_job_is_409_naming_its_state(farm_api, state):
    job_id = _in_state(farm_api, state)
    assert_problem(patch(farm_api, job_id, {"priority": 3}), 409, "job-finished", f"is {state}")
    assert farm_api.get(f"/v1/jobs/{job_id}").json()["priority"] == 0


def test_patch_bodies_are_checked(api):
    job_id = _in_state(api, "queued")
    assert_problem(patch(api, UNKNOWN, {"priority": 1}), 404, "job-not-found")
    for body, words in (
        ({"priority": "high"}, ["body.priority", "integer"]),
        ({"priority": "5"}, ["body.priority", "integer"]),
        ({"priority": 2.5}, ["body.priority", "integer"]),
        ({"priority": True}, ["body.priority"]),
        ({"priority": 1_000_001}, ["body.priority", "1000000"]),
        ({"priority": 1, "status": "queued"}, ["body.status"]),
        ({}, ["body.priority", "Field required"]),
        (b"{not json", ["body", "priority"]),
    ):
        assert_problem(patch(api, job_id, body), 422, "invalid-request", *words)
    big = b'{"priority": 1' + b" " * 2000 + b"}"
    assert_problem(patch(api, job_id, big), 413, "body-too-large")
    r = patch(api, job_id, {"priority": 1}, headers={"Content-Type": "text/plain"})
    assert_problem(r, 415, "application/json")
    assert api.get(f"/v1/jobs/{job_id}").json()["priority"] == 0  # none of them changed it
    r = patch(api, job_id, b'{"priority": 16384.0}')  # an integer, as JSON Schema says
    assert r.status_code == 200 and r.json()["priority"] == 16384


# -- retry ----------------------------------------------------------------------


@pytest.mark.parametrize("state", ["failed", "cancelled"])
def test_retry_requeues_a_failed_or_cancelled_job(farm_api, state):
    job_id = _in_state(farm_api, state)
    r = farm_api.post(f"/v1/jobs/{job_id}/retry")
    assert r.status_code == 200, r.text
    job = r.json()
    assert (job["status"], job["error"], job["finished_at"], job["attempts"]) == (
        "queued", None, None, 1,
    )  # fmt: skip
    claim = farm_api.app.state.store.claim("w2", lease_seconds=30)
    assert (claim.job.id, claim.attempt) == (job_id, 2)


@pytest.mark.parametrize("state", ["queued", "running", "succeeded"])
def test_retry_in_another_state_is_409_naming_it(farm_api, state):
    job_id = _in_state(farm_api, state)
    r = farm_api.post(f"/v1/jobs/{job_id}/retry")
    assert_problem(r, 409, "job-not-retryable", f"is {state}", "failed or cancelled")
    assert farm_api.get(f"/v1/jobs/{job_id}").json()["status"] == state


def test_retry_of_failed_frames_and_bad_requests(api):
    job_id = _in_state(api, "failed")
    r = api.post(f"/v1/jobs/{job_id}/retry", params={"frames": "failed"})
    assert_problem(r, 409, "job-has-no-frames", "without ?frames=failed")
    r = api.post(f"/v1/jobs/{job_id}/retry", params={"frames": "all"})
    assert_problem(r, 422, "query.frames")
    assert_problem(api.post(f"/v1/jobs/{UNKNOWN}/retry"), 404, "job-not-found")
    assert api.get(f"/v1/jobs/{job_id}").json()["status"] == "failed"


# -- submit, list, waiting ---------------------------------------------------------


def test_name_labels_requires_at_submit_and_the_list_filters(farm_api):
    r = submit(farm_api, name="hero", labels=["shot=sq010", "dept=light"], requires="fp64")
    assert r.status_code == 202, r.text
    hero = r.json()
    assert (hero["name"], hero["labels"], hero["requires"]) == (
        "hero", {"shot": "sq010", "dept": "light"}, ["fp64"],
    )  # fmt: skip
    time.sleep(0.01)
    other = submit(farm_api, labels=["shot=sq010"]).json()
    plain = submit(farm_api).json()
    assert {"name", "labels", "requires"}.isdisjoint(plain)  # sent only when set

    def ids(**params):
        r = farm_api.get("/v1/jobs", params=params)
        assert r.status_code == 200, r.text
        return [j["id"] for j in r.json()["jobs"]]

    assert ids(label="shot=sq010") == [other["id"], hero["id"]]
    assert ids(label=["shot=sq010", "dept=light"]) == [hero["id"]]
    assert ids(created_after=hero["created_at"]) == [plain["id"], other["id"]]
    assert ids(created_before=other["created_at"]) == [hero["id"]]
    assert ids(label="shot=sq010", status="succeeded") == []
    page = farm_api.get("/v1/jobs", params={"label": "shot=sq010", "limit": 1}).json()
    assert [j["id"] for j in page["jobs"]] == [other["id"]]
    nxt = farm_api.get("/v1/jobs", params={"label": "shot=sq010", "cursor": page["next"]})
    assert [j["id"] for j in nxt.json()["jobs"]] == [hero["id"]]


def test_bad_names_labels_tags_and_times_are_422_naming_the_parameter(api):
    for params, path in (
        ({"labels": "shot"}, "query.labels"),
        ({"labels": "Shot=1"}, "query.labels"),
        ({"requires": "FP64"}, "query.requires"),
        ({"requires": [f"t{i}" for i in range(17)]}, "query.requires"),
        ({"requires": "fp64,big"}, "query.requires"),  # one tag a value: the pattern's rule
        ({"labels": "a=1,b=2"}, "query.labels"),
        ({"name": "n" * 201}, "query.name"),
        ({"name": "a\tb"}, "query.name"),
    ):
        assert_problem(submit(api, **params), 422, "invalid-request", path)
    assert_problem(api.get("/v1/jobs", params={"label": "x"}), 422, "query.label")
    for bad in ("yesterday", "4.85e16", "2026-12-15T10:00:00", "2026-02-30T00:00:00Z"):
        r = api.get("/v1/jobs", params={"created_after": bad})
        assert_problem(r, 422, "query.created_after", "RFC 3339")
    r = api.get("/v1/jobs", params={"created_before": "0000-01-01T00:00:00+05:00"})
    assert r.status_code == 200 and r.json()["jobs"] == []  # clamped to year 1
    assert api.get("/v1/jobs").json()["jobs"] == []  # nothing was queued


def test_an_idempotency_key_compares_the_farm_parameters(api):
    key = {"Idempotency-Key": "k-farm"}
    first = submit(api, headers=key, requires=["fp64", "big"], labels="a=1")
    assert first.status_code == 202
    again = submit(api, headers=key, requires=["big", "fp64", "big"], labels="a=1")
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
    assert_problem(submit(api, headers=key, requires="big"), 422, "idempotency-key-reused")


def test_waiting_says_why_no_live_worker_can_run_a_job(farm_api):
    store = farm_api.app.state.store
    job = submit(farm_api, requires="fp64").json()
    assert "no live worker on this server" in job["waiting"]["reason"]
    store.register_worker("h:1:a", lease_seconds=30, host="h", pid=1, tags=("big",))
    got = farm_api.get(f"/v1/jobs/{job['id']}").json()
    assert "no live worker carries tag(s) fp64" in got["waiting"]["reason"]
    workers = farm_api.get("/v1/workers").json()["workers"]
    assert [w["tags"] for w in workers] == [["big"]]
    plain = submit(farm_api).json()
    assert "waiting" not in plain  # the big worker can run it
    store.register_worker("h:2:b", lease_seconds=30, host="h", pid=2, tags=("fp64",))
    listed = farm_api.get("/v1/jobs").json()["jobs"]
    assert all("waiting" not in j for j in listed)
    store.worker_stopped("h:2:b")
    listed = {j["id"]: j for j in farm_api.get("/v1/jobs").json()["jobs"]}
    assert "fp64" in listed[job["id"]]["waiting"]["reason"] and "waiting" not in listed[plain["id"]]


# -- a real server, a tagged worker, the CLI ----------------------------------------


@pytest.mark.slow
def test_tagged_worker_priority_and_retry_through_the_cli(tmp_path):
    scene_path, _ = small_scene(tmp_path, width=48, height=27)
    server = launch(tmp_path / "data", workers=1, args=("--worker-tags", "big"))
    url = ("--server", server.url)
    try:
        # /healthz answers before the worker process has registered: wait for it, so
        # the reason below is about tags, not about no worker at all
        deadline = time.monotonic() + 60
        while not server.client().get("/v1/workers", params={"state": "active"}).json()["workers"]:
            assert time.monotonic() < deadline, server.output()[-3000:]
            time.sleep(0.1)
        # nothing live carries gpu: --wait --timeout gives up naming why
        res = brass("submit", str(scene_path), "--requires", "gpu", "--wait", "--timeout", "3",
                    "--name", "needs a gpu", "--label", "shot=a", *url)  # fmt: skip
        assert res.returncode == 1, res.stderr
        assert "still queued after 3 s (--timeout)" in res.stderr
        assert "no live worker carries tag(s) gpu" in res.stderr, res.stderr
        (gpu,) = json.loads(brass("jobs", "--json", "--label", "shot=a", *url).stdout)["jobs"]
        assert (gpu["name"], gpu["requires"], gpu["status"]) == ("needs a gpu", ["gpu"], "queued")
        res = brass("priority", gpu["id"], "7", "--json", *url)
        assert res.returncode == 0 and json.loads(res.stdout)["priority"] == 7, res.stderr

        # the worker carries big: it renders the job that requires it
        out = tmp_path / "big.png"
        res = brass("submit", str(scene_path), "--requires", "big", "--label", "shot=b",
                    "-o", str(out), "-q", *url)  # fmt: skip
        assert res.returncode == 0, res.stderr
        assert out.stat().st_size > 0
        (worker,) = server.client().get("/v1/workers").json()["workers"]
        assert "big" in worker["tags"]

        # cancel the gpu job, retry it without the tag requirement's worker: still
        # waiting; a finished job's priority cannot change any more
        assert brass("cancel", gpu["id"], *url).returncode == 0
        res = brass("priority", gpu["id"], "1", *url)
        assert res.returncode == 1 and "409" in res.stderr
        res = brass("retry", gpu["id"], "--json", *url)
        assert res.returncode == 0, res.stderr
        assert json.loads(res.stdout)["status"] == "queued"
        res = brass("jobs", "--label", "shot=b", "--status", "succeeded", "--since", "10m", *url)
        assert res.returncode == 0 and res.stdout.count("succeeded") == 1, res.stdout
        res = brass("retry", gpu["id"], *url)  # queued now: not retryable
        assert res.returncode == 1 and "409" in res.stderr and "is queued" in res.stderr
        job = wait_job(server.client(), gpu["id"], until=("queued",), timeout=5)
        assert "gpu" in job["waiting"]["reason"]
    finally:
        assert server.stop() == 0


def test_the_cli_checks_farm_options_before_sending(tmp_path):
    from datetime import UTC, datetime, timedelta

    from service.cli.farm_cli import since

    assert abs(since("10m") - (datetime.now(UTC) - timedelta(minutes=10))) < timedelta(seconds=5)
    assert since("2026-12-15T10:00:00") == datetime(2026, 12, 15, 10, tzinfo=UTC)
    for args, words in (
        (("worker", "--tags", "BAD", "--data-dir", str(tmp_path)), "worker_tags"),
        (("submit", "x.json", "--requires", "a b"), "--requires"),
        (("submit", "x.json", "--name", "a\nb"), "control characters"),
        (("jobs", "--since", "yesterday"), "neither a duration"),
    ):
        res = brass(*args)
        assert res.returncode == 2 and words in res.stderr, (args, res.stderr)
