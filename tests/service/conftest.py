"""Fixtures for the service tests.

* ``api``: an in-process app (FastAPI's TestClient) on a SQLite file in tmp_path, no
  workers: for the pure API parts (validation, problem+json, auth, limits).
* ``start_server``: real ``brass serve`` subprocesses (uvicorn on 127.0.0.1, a free
  port, real worker processes) over a data directory in tmp_path.
* ``server`` / ``http``: one such server with one worker, shared by a test module.
* ``start_worker``: real ``brass worker`` subprocesses (for API hosts started with
  ``--workers 0`` on a shared database).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

REPO = Path(__file__).resolve().parents[2]
EXAMPLES = REPO / "examples"
JSON = {"Content-Type": "application/json"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def example(name: str, width: int = 96, height: int = 72, **render) -> dict:
    """An example scene, shrunk (≤ 96×72, keeping the aspect ratio) for speed."""
    doc = json.loads((EXAMPLES / name).read_text())
    cam = doc["camera"]
    scale = min(width / cam["width"], height / cam["height"])
    cam["width"], cam["height"] = (
        max(1, round(cam["width"] * scale)),
        max(1, round(cam["height"] * scale)),
    )
    doc.setdefault("render", {}).update(render)
    return doc


def heavy_scene(width: int, height: int, spp: int = 256) -> dict:
    """Many mirror spheres over a floor, shadows and deep reflections: a slow scene."""
    objects = [
        {
            "type": "sphere",
            "center": [(i % 10) - 4.5, (i // 10) * 0.7 - 1.5, -(i % 7) * 0.8],
            "radius": 0.33,
            "material": "chrome",
        }
        for i in range(60)
    ]
    objects.append(
        {"type": "plane", "point": [0, -2, 0], "normal": [0, 1, 0], "material": "pewter"}
    )
    return {
        "version": 1,
        "camera": {"position": [0, 0, 6], "look_at": [0, 0, 0], "width": width, "height": height},
        "lights": [
            {"type": "point", "position": [-5, 5, 5]},
            {"type": "point", "position": [5, 5, 5]},
        ],
        "materials": {
            "chrome": {
                "ambient": [0.1, 0.1, 0.1],
                "diffuse": [0.3, 0.3, 0.3],
                "specular": [0.8, 0.8, 0.8],
                "shininess": 60,
                "reflectivity": 0.8,
            }
        },
        "objects": objects,
        "render": {"samples_per_pixel": spp, "max_depth": 8, "shadows": True},
    }


HEAVY_SECONDS = 2.5


@pytest.fixture(scope="session")
def heavy_doc() -> dict:
    """A scene that renders in about HEAVY_SECONDS here, for tests that need a job to be
    running for a while (cancel, kill, progress). Sized once per session from a probe
    render, since the kernel's speed changes from one version to the next."""
    from kernels.render import render
    from kernels.scene import parse_scene

    probe = parse_scene(heavy_scene(64, 48))
    render(probe)  # the build
    seconds = max(render(probe).stats["kernel_seconds"], 1e-4)
    scale = min(max((HEAVY_SECONDS / seconds) ** 0.5, 1.0), 12.0)
    return heavy_scene(round(64 * scale), round(48 * scale))


@dataclass
class Server:
    """A running ``brass serve`` subprocess."""

    proc: subprocess.Popen
    port: int
    data_dir: Path
    log: Path
    token: str | None = None
    clients: list[httpx.Client] = field(default_factory=list)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def client(self, *, authorized: bool = True) -> httpx.Client:
        headers = {"Authorization": f"Bearer {self.token}"} if self.token and authorized else {}
        c = httpx.Client(base_url=self.url, headers=headers, timeout=30.0)
        self.clients.append(c)
        return c

    def worker_pids(self) -> list[int]:
        """The server's child processes (of any of its threads: restarts come from one)."""
        pids = []
        for children in Path(f"/proc/{self.proc.pid}/task").glob("*/children"):
            with contextlib.suppress(OSError):
                pids += [int(p) for p in children.read_text().split()]
        return sorted(pids)

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    def stop(self, timeout: float = 60.0) -> int:
        """SIGTERM and wait: the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(
                f"brass serve did not stop in {timeout} s:\n{self.output()[-3000:]}"
            ) from None

    def kill(self) -> None:
        """SIGKILL the server and its workers at once (a crash: nobody cleans up)."""
        victims = [*self.worker_pids(), self.proc.pid]
        for pid in victims:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        self.proc.wait(timeout=10)
        assert wait_gone(victims[:-1], timeout=10)

    def close_clients(self) -> None:
        for c in self.clients:
            c.close()


def alive(pid: int) -> bool:
    """``pid`` exists and is not a zombie (which its new parent may be slow to reap)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rpartition(")")[2].split()[0] != "Z"


def wait_gone(pids: list[int], timeout: float) -> bool:
    """Wait until none of ``pids`` (not our children) is alive; False on timeout."""
    deadline = time.monotonic() + timeout
    while any(alive(pid) for pid in pids):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def _test_env(extra: dict[str, str] | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("BRASS_")}
    env.update(
        {
            "BRASS_LEASE_SECONDS": "3",
            "BRASS_SHUTDOWN_GRACE_SECONDS": "30",
            "BRASS_TILE_ROWS": "8",  # progress, cancel and shutdown act between tiles
            "PYTHONUNBUFFERED": "1",
        }
    )
    env.update(extra or {})
    return env


def launch(
    data_dir: Path,
    *,
    workers: int = 1,
    env: dict[str, str] | None = None,
    args: tuple[str, ...] = (),
    port: int | None = None,
    token: str | None = None,
    ready_timeout: float = 60.0,
) -> Server:
    """Start ``brass serve`` and wait until /healthz answers."""
    port = port or free_port()
    data_dir.mkdir(parents=True, exist_ok=True)
    log = data_dir.parent / f"{data_dir.name}-serve-{port}.log"
    env = _test_env(env)
    if token:
        env["BRASS_TOKEN"] = token
    cmd = [
        sys.executable,
        "-m",
        "service",
        "serve",
        "--port",
        str(port),
        "--data-dir",
        str(data_dir),
    ]
    cmd += ["--workers", str(workers), *args]
    with open(log, "ab") as out:
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)
    server = Server(proc, port, data_dir, log, token)
    deadline = time.monotonic() + ready_timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(
                f"brass serve exited with {proc.returncode}:\n{server.output()[-3000:]}"
            )
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"{server.url}/healthz", timeout=5).status_code == 200:
                return server
        time.sleep(0.1)
    server.kill()
    raise AssertionError(
        f"brass serve did not answer in {ready_timeout} s:\n{server.output()[-3000:]}"
    )


@pytest.fixture
def start_server(tmp_path) -> Iterator[Callable[..., Server]]:
    """``start_server(data_dir=None, **launch kwargs)``; every server is stopped afterwards."""
    servers: list[Server] = []

    def start(data_dir: Path | None = None, **kw) -> Server:
        server = launch(data_dir or tmp_path / "data", **kw)
        servers.append(server)
        return server

    yield start
    for s in servers:
        s.close_clients()
        if s.proc.poll() is None:
            with contextlib.suppress(AssertionError):
                s.stop(timeout=30)


@dataclass
class WorkerProc:
    """A running ``brass worker`` subprocess."""

    proc: subprocess.Popen
    data_dir: Path
    log: Path

    def output(self) -> str:
        return self.log.read_text(errors="replace")


def launch_worker(
    database: str, data_dir: Path, *, env: dict[str, str] | None = None
) -> WorkerProc:
    """Start ``brass worker --database DATABASE --data-dir DATA_DIR`` (no waiting)."""
    data_dir.mkdir(parents=True, exist_ok=True)
    log = data_dir.parent / f"{data_dir.name}-worker.log"
    cmd = [sys.executable, "-m", "service", "worker", "--database", database]
    cmd += ["--data-dir", str(data_dir)]
    with open(log, "ab") as out:
        proc = subprocess.Popen(
            cmd, cwd=REPO, env=_test_env(env), stdout=out, stderr=subprocess.STDOUT
        )
    return WorkerProc(proc, data_dir, log)


@pytest.fixture
def start_worker() -> Iterator[Callable[..., WorkerProc]]:
    """``start_worker(database, data_dir, env=None)``; every worker is stopped afterwards."""
    workers: list[WorkerProc] = []

    def start(database: str, data_dir: Path, **kw) -> WorkerProc:
        worker = launch_worker(database, data_dir, **kw)
        workers.append(worker)
        return worker

    yield start
    for w in workers:
        if w.proc.poll() is None:
            w.proc.send_signal(signal.SIGTERM)
    for w in workers:
        try:
            w.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            w.proc.kill()
            w.proc.wait()


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[Server]:
    limits = {"BRASS_MAX_BODY_BYTES": str(1 << 20), "BRASS_MAX_PRIMITIVES": "10000"}
    s = launch(tmp_path_factory.mktemp("shared") / "data", workers=1, env=limits)
    yield s
    s.close_clients()
    s.stop()


@pytest.fixture
def http(server) -> httpx.Client:
    return server.client()


def wait_job(
    client: httpx.Client,
    job_id: str,
    *,
    until=("succeeded", "failed", "cancelled"),
    timeout: float = 60.0,
) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in until:
            return job
        if time.monotonic() > deadline:
            raise AssertionError(f"job {job_id} still {job['status']} after {timeout} s: {job}")
        time.sleep(0.05)


# --- the in-process app


@pytest.fixture
def make_api(tmp_path, monkeypatch) -> Iterator[Callable[..., object]]:
    """``make_api(**settings)`` -> a TestClient over a fresh app (no workers)."""
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings

    for name in list(os.environ):
        if name.startswith("BRASS_"):
            monkeypatch.delenv(name)
    clients = []

    def make(**settings):
        data = tmp_path / f"api{len(clients)}"
        app = create_app(Settings(data_dir=data, **settings))
        client = TestClient(app, base_url="http://localhost")  # a Host the app serves
        client.__enter__()
        clients.append(client)
        return client

    yield make
    for c in clients:
        c.__exit__(None, None, None)
        c.app.state.store.close()


@pytest.fixture
def api(make_api):
    return make_api()
