"""Fixtures for the job tests.

``store`` is parametrised over the storage backends: every test that takes it is
part of the contract suite each backend must pass (as huey's storage tests are):
SQLite (a file in tmp_path) and PostgreSQL (a fresh schema per test on the test
cluster, see ``tests/conftest.py``; skipped without one, failed under CI).
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest

from jobs.store import JobStore

BACKENDS = ["sqlite", "postgresql"]


class FakeClock:
    """A settable UTC clock, for lease and expiry behaviour without sleeping."""

    def __init__(self, start: datetime | None = None):
        self.t = start or datetime(2026, 12, 14, 12, 0, 0, tzinfo=UTC)

    def __call__(self) -> datetime:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += timedelta(seconds=seconds)


@pytest.fixture(params=BACKENDS)
def store_url(request, tmp_path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path}/data/jobs.db"
    if request.param == "postgresql":
        return request.getfixturevalue("pg_schema_url")
    raise AssertionError(request.param)


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def store(store_url, clock):
    """A fresh, migrated store on a fake clock that only moves when told."""
    s = JobStore(store_url, clock=clock)
    yield s
    s.close()


@pytest.fixture
def data_dir(tmp_path):
    return tmp_path / "data"


@pytest.fixture
def images(data_dir):
    """Image files under data_dir (what a worker on SQLite uses)."""
    from jobs.images import FileImageStore

    return FileImageStore(data_dir)


@pytest.fixture
def worker_images(store_url, data_dir):
    """The image store a worker process on ``store_url`` uses (``open_image_store``):
    files for SQLite, the database for PostgreSQL."""
    from jobs.images import open_image_store

    s = JobStore(store_url)
    yield open_image_store(s, data_dir)
    s.close()


@pytest.fixture(scope="session")
def renderer():
    """One OpenCL context (PoCL) for every in-process worker test."""
    from kernels.render import Renderer

    return Renderer()


@pytest.fixture(scope="session")
def slow_scene(renderer) -> dict:
    """A scene that takes about 2 s here at 8-row tiles (calibrated, so the tests that
    interrupt a render keep working when the kernel gets faster)."""
    from tests.jobs.helpers import calibrated_scene

    return calibrated_scene(renderer, 2.0)
