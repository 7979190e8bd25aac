"""Settings as the one source of defaults, and what they hand to worker processes."""

from __future__ import annotations

import dataclasses
import inspect
import os

import pytest

from jobs.store import JobStore
from jobs.worker import Worker
from kernels.scene import SceneLimits
from service.settings import Settings


@pytest.fixture(autouse=True)
def clean_environment(monkeypatch):
    for name in list(os.environ):
        if name.startswith("BRASS_"):
            monkeypatch.delenv(name)


def test_scene_limit_defaults_are_scene_limits():
    assert Settings().scene_limits == SceneLimits()
    for f in dataclasses.fields(SceneLimits):
        assert Settings.model_fields[f.name].default == f.default


def test_a_worker_takes_every_option_from_settings(tmp_path):
    settings = Settings(data_dir=tmp_path, poll_seconds=0.7, shutdown_grace_seconds=4)
    options = settings.worker_options()
    accepted = inspect.signature(Worker).parameters
    assert set(options) <= set(accepted)
    with JobStore(settings.database) as store:
        worker = Worker(store, images=None, **options)
        assert worker.poll_seconds == 0.7 and worker.shutdown_grace == 4
        assert worker.lease_seconds == settings.lease_seconds
        assert worker.idle_poll_seconds == settings.idle_poll_seconds
        assert worker.limits == settings.scene_limits


def test_worker_environment_round_trips_and_keeps_the_token_out(tmp_path, monkeypatch):
    settings = Settings(
        data_dir=tmp_path,
        database_url="postgresql+psycopg://brass:pw@db/brass",
        token="t0ken",
        workers=3,
        tile_rows=8,
    )
    env = settings.worker_environment()
    assert env["BRASS_DATABASE_URL"] == "postgresql+psycopg://brass:pw@db/brass"
    assert "BRASS_TOKEN" not in env and "t0ken" not in env.values()
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    child = Settings()
    assert child.model_dump(exclude={"token"}) == settings.model_dump(exclude={"token"})


def test_token_file_gives_the_token(tmp_path):
    path = tmp_path / "token"
    path.write_text("from-file\nignored\n")
    assert Settings(token_file=path).token_value == "from-file"
    assert Settings(token_file=path, token="direct").token_value == "direct"
    with pytest.raises(ValueError, match="token_file"):
        _ = Settings(token_file=tmp_path / "missing").token_value


def test_reading_the_settings_loads_no_job_store_and_no_geometry_code():
    """The API process and ``brass render`` read the settings: their defaults come
    from modules that import nothing (jobs.defaults, kernels.defaults)."""
    import subprocess
    import sys

    probe = "import sys, service.settings; print(' '.join(sorted(sys.modules)))"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                          timeout=60, check=True)  # fmt: skip
    loaded = set(done.stdout.split())
    for module in ("sqlalchemy", "kernels.geocache", "kernels.bvh", "kernels.instancing"):
        assert module not in loaded, module
