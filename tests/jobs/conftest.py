"""Fixtures for the job tests.

``store`` is parametrised over the storage backends: every test that takes it is
part of the contract suite each backend must pass (as huey's storage tests are).
Only SQLite exists now; the PostgreSQL backend adds its param to ``BACKENDS``.
"""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest

from jobs.store import JobStore

BACKENDS = ["sqlite"]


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
    from jobs.images import ImageStore

    return ImageStore(data_dir)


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
