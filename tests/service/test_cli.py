"""The ``brass`` CLI's argument and settings errors, secrets and waiting (real processes)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from tests.service.conftest import launch, wait_gone
from tests.service.test_cli_render import brass, small_scene

TOKEN = "cli-test-token-0123"


def assert_usage_error(res, *words: str) -> None:
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    assert "Traceback" not in res.stderr
    for word in words:
        assert word in res.stderr, res.stderr


def test_render_spp_0_exits_2_naming_the_option(tmp_path):
    scene_path, _ = small_scene(tmp_path)
    out = tmp_path / "x.png"
    for bad in ("0", "-3", "two"):
        res = brass("render", str(scene_path), "-o", str(out), "--spp", bad)
        assert_usage_error(res, "--spp")
    assert not out.exists()


@pytest.mark.parametrize(
    "command",
    [
        ["render", "{scene}", "-o", "{out}"],
        ["devices"],
        ["worker", "--data-dir", "{data}"],
        ["submit", "{scene}"],
        ["jobs"],
        ["serve", "--data-dir", "{data}"],
    ],
)
def test_a_bad_setting_exits_2_naming_it(tmp_path, command):
    scene_path, _ = small_scene(tmp_path)
    fill = {"{scene}": str(scene_path), "{out}": str(tmp_path / "x.png")}
    fill["{data}"] = str(tmp_path / "data")
    args = [fill.get(a, a) for a in command]
    res = brass(*args, env={"BRASS_LEASE_SECONDS": "soon", "BRASS_SERVER": "http://127.0.0.1:9"})
    assert_usage_error(res, "lease_seconds", "BRASS_LEASE_SECONDS", "'soon'")
    assert not (tmp_path / "x.png").exists()


def test_an_unreadable_token_file_exits_2_naming_it(tmp_path):
    res = brass("jobs", "--token-file", str(tmp_path / "nope"), "--server", "http://127.0.0.1:9")
    assert_usage_error(res, "token_file", "nope")
    (tmp_path / "empty").write_text("\n")
    res = brass("jobs", env={"BRASS_TOKEN_FILE": str(tmp_path / "empty")})
    assert_usage_error(res, "token_file", "empty")


def cmdline(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()


def environ(pid: int) -> dict[str, str]:
    items = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    return dict(i.decode().split("=", 1) for i in items if b"=" in i)


@pytest.mark.slow
def test_serve_passes_the_database_url_to_workers_in_the_environment(tmp_path):
    """``ps`` shows command lines to every user: the URL and the token stay off them."""
    db = f"sqlite:///{tmp_path / 'elsewhere' / 'jobs.db'}"
    (tmp_path / "elsewhere").mkdir()
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    server = launch(
        tmp_path / "data",
        workers=1,
        args=("--database", db, "--token-file", str(token_file)),
    )
    try:
        deadline = time.monotonic() + 30
        while not server.worker_pids() and time.monotonic() < deadline:
            time.sleep(0.1)
        (pid,) = server.worker_pids()
        line = cmdline(pid)
        assert " worker " in f"{line} " and db not in line and TOKEN not in line
        assert "--database" not in line and "--token" not in line
        assert environ(pid)["BRASS_DATABASE_URL"] == db
        assert "BRASS_TOKEN" not in environ(pid)  # a worker does not need it
        # the token file is the server's token: a client reading the same file gets in
        res = brass("jobs", "--json", "--server", server.url, "--token-file", str(token_file))
        assert res.returncode == 0, res.stderr
        assert json.loads(res.stdout)["jobs"] == []
        res = brass("jobs", "--server", server.url)
        assert res.returncode == 1 and "401" in res.stderr
    finally:
        pids = server.worker_pids()
        assert server.stop() == 0
        assert wait_gone(pids, timeout=10)


@pytest.mark.slow
def test_submit_wait_times_out_with_a_hint_when_no_worker_is_alive(tmp_path):
    scene_path, _ = small_scene(tmp_path)
    server = launch(tmp_path / "data", workers=0)
    try:
        t0 = time.monotonic()
        res = brass("submit", str(scene_path), "--wait", "--timeout", "3", "--server", server.url)
        elapsed = time.monotonic() - t0
        assert res.returncode == 1, res.stderr
        assert "still queued after 3 s (--timeout)" in res.stderr
        assert "no live worker on this server" in res.stderr
        assert "Traceback" not in res.stderr
        assert elapsed < 30  # 3 s of waiting plus two interpreter starts on a busy machine
        # the job is still there, queued: giving up waiting lost nothing
        res = brass("jobs", "--json", "--server", server.url)
        (job,) = json.loads(res.stdout)["jobs"]
        assert job["status"] == "queued"
        res = brass("submit", str(scene_path), "--wait", "--timeout", "0", "--server", server.url)
        assert_usage_error(res, "--timeout")
    finally:
        assert server.stop() == 0


def test_get_cancel_retry_jobs_workers(server, heavy_doc, tmp_path):
    """Every client command against a real server and worker."""
    import httpx

    scene = tmp_path / "heavy.json"
    scene.write_text(json.dumps(heavy_doc))
    url = ("--server", server.url)
    res = brass("submit", str(scene), *url)
    assert res.returncode == 0, res.stderr
    # a second heavy job waits behind the first (one worker), so it is still queued
    # or running (never finished) when the cancel lands, however slow the machine
    first = res.stdout.strip()
    job_id = httpx.post(f"{server.url}/v1/jobs", json=heavy_doc).json()["id"]
    assert httpx.get(f"{server.url}/v1/jobs/{job_id}").json()["status"] in ("queued", "running")
    res = brass("cancel", job_id, *url)
    assert res.returncode == 0 and f"{job_id}  cancelled" in res.stdout, res.stderr
    res = brass("workers", "--state", "active", *url)
    assert res.returncode == 0 and "active" in res.stdout and "pthread" in res.stdout, res.stdout
    res = brass("cancel", job_id, *url)
    assert res.returncode == 1 and "409" in res.stderr
    res = brass("get", job_id, "--json", *url)
    assert res.returncode == 0 and json.loads(res.stdout)["status"] == "cancelled"
    res = brass("get", job_id, *url, "-o", str(tmp_path / "x.png"))
    assert res.returncode == 1 and f"job {job_id} cancelled" in res.stderr
    assert not (tmp_path / "x.png").exists()

    res = brass("jobs", "--status", "cancelled", *url)
    assert res.returncode == 0 and job_id in res.stdout
    res = brass("retry", job_id, *url)  # POST /v1/jobs/{id}/retry: queued again
    assert res.returncode == 0 and f"{job_id}  queued" in res.stdout, res.stderr
    res = brass("retry", job_id, *url)  # queued, or running once the first one is done
    assert res.returncode == 1 and "409" in res.stderr and "can be retried" in res.stderr
    assert "Traceback" not in res.stderr
    brass("cancel", job_id, *url)
    res = brass("get", "no-such-job", *url)
    assert res.returncode == 1 and "404" in res.stderr
    brass("cancel", first, *url)  # frees the worker for the next test (or it had finished)


def test_submit_with_overrides_then_get_the_image(server, tmp_path):
    scene_path, _ = small_scene(tmp_path)
    url = ("--server", server.url)
    out = tmp_path / "o.exr"
    res = brass("submit", str(scene_path), *url, "--width", "40", "--height", "30",
                "-D", "camera.fov_y=30", "-o", str(out))  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "succeeded" in res.stderr and "\x1b" not in res.stderr  # plain lines in a pipe
    from brass.scene import load_scene
    from kernels.image import read_image
    from kernels.render import Renderer

    want = load_scene(scene_path, {"camera.width": 40, "camera.height": 30, "camera.fov_y": 30})
    image, _ = read_image(out)
    np.testing.assert_array_equal(image, Renderer().render(want).image)
    job_id = res.stdout.split("job ")[1].split(",")[0]
    again = tmp_path / "again.png"
    res = brass("get", job_id, *url, "-o", str(again), "-q")
    assert res.returncode == 0 and again.stat().st_size > 0, res.stderr
    res = brass("submit", str(scene_path), *url, "-D", "camera.fov_y=200")
    assert_usage_error(res, "camera.fov_y: must be < 180")
