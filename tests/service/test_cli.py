"""The ``brass`` CLI's argument and settings errors, secrets and waiting (real processes)."""

from __future__ import annotations

import json
import time
from pathlib import Path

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
