"""Fixtures shared by every test package: paths, the OpenCL renderer, PostgreSQL; and
the ``--serial`` option.

PostgreSQL tests need ``BRASS_TEST_POSTGRES_URL`` (``.ci/run`` starts a throwaway
cluster with ``scripts/start-postgres`` and exports it). Without it they are skipped,
with the reason, except under CI (``CI`` set), where they fail: CI must never pass by
skipping them.

``scripts/test`` runs the suite in two processes (pytest-xdist, ``-n 2 --serial=exclude``)
and then the tests marked ``serial`` alone (``--serial=only``): those restart the shared
PostgreSQL, or hold a render to a bound in seconds that the other process's load would
break.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
# The contract's example scenes live beside the checkout (../shared/scenes);
# examples/ holds the project's own copies, so tests run from a bare clone too.
SHARED_SCENES = ROOT.parent / "shared" / "scenes"

SERIAL_MODES = ("include", "exclude", "only")

ACCURACY_ROW = "brass-accuracy"
"""The ``user_properties`` key of a kernel-vs-reference row (tests/kernels/conftest.py)."""
_accuracy_rows: list[tuple] = []


def pytest_addoption(parser):
    parser.addoption(
        "--serial",
        choices=SERIAL_MODES,
        default="include",
        help="the tests marked serial: run them with the rest (include, the default), "
        "leave them out (exclude: what a parallel run, -n, needs) or run only them",
    )


def pytest_configure(config):
    parallel = config.getoption("numprocesses", None) and not hasattr(config, "workerinput")
    if parallel and config.getoption("serial") == "include":
        raise pytest.UsageError(
            "-n runs tests side by side, and the tests marked serial must run alone: "
            "add --serial=exclude, then run them with --serial=only (as scripts/test does)"
        )


def pytest_collection_modifyitems(config, items):
    mode = config.getoption("serial")
    if mode == "include":
        return
    only = mode == "only"
    keep, drop = [], []
    for item in items:
        (keep if (item.get_closest_marker("serial") is not None) == only else drop).append(item)
    if drop:
        config.hook.pytest_deselected(items=drop)
        items[:] = keep


@pytest.fixture(scope="session")
def renderer():
    """One OpenCL context and queue on the PoCL CPU device for the whole run.

    A missing device is an error, not a skip: the kernel tests are the point.
    """
    from kernels.render import Renderer

    return Renderer()


PG_ENV = "BRASS_TEST_POSTGRES_URL"


@pytest.fixture(scope="session")
def postgres_url() -> str:
    """The test PostgreSQL's URL (``postgresql+psycopg://...``); see the module docstring."""
    url = os.environ.get(PG_ENV)
    if not url:
        if os.environ.get("CI"):
            pytest.fail(
                f"{PG_ENV} is not set: CI must start PostgreSQL (export "
                f"{PG_ENV}=$(bash scripts/start-postgres), as .ci/run does)"
            )
        pytest.skip(
            f"no PostgreSQL for this test: export {PG_ENV}=$(bash scripts/start-postgres) "
            "to run the PostgreSQL tests"
        )
    return url


@pytest.fixture(scope="session")
def pg_admin(postgres_url):
    """An engine on the test database, for creating and dropping test schemas."""
    import sqlalchemy as sa

    engine = sa.create_engine(postgres_url, poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as conn:
            conn.exec_driver_sql("SELECT 1")
    except sa.exc.OperationalError as exc:
        pytest.fail(f"{PG_ENV}={postgres_url} does not answer: {exc}")
    yield engine
    engine.dispose()


@pytest.fixture
def pg_schema_url(postgres_url, pg_admin):
    """A fresh, empty schema for one test: the URL sets it as the search_path, so the
    store migrates and uses only it. Dropped afterwards."""
    from sqlalchemy.engine import make_url

    name = f"t_{uuid.uuid4().hex[:12]}"
    with pg_admin.begin() as conn:
        conn.exec_driver_sql(f"CREATE SCHEMA {name}")
    url = make_url(postgres_url).update_query_dict({"options": f"-csearch_path={name}"})
    yield url.render_as_string(hide_password=False)
    try:
        with pg_admin.begin() as conn:
            conn.exec_driver_sql("SET LOCAL lock_timeout = '10s'")
            conn.exec_driver_sql(f"DROP SCHEMA {name} CASCADE")
    except Exception as exc:  # a killed process's session still holds a lock: leave it
        print(f"could not drop test schema {name}: {exc}")


def pytest_runtest_logreport(report):
    # The teardown report carries every property the test added; under xdist it is
    # the worker's report, relayed to this process.
    if report.when == "teardown":
        rows = (tuple(row) for key, row in report.user_properties if key == ACCURACY_ROW)
        _accuracy_rows.extend(rows)


def _case(row: tuple) -> str:
    return row[0]


def pytest_terminal_summary(terminalreporter):
    if not _accuracy_rows:
        return
    tr = terminalreporter
    tr.section("kernel vs float64 reference")
    tr.write_line(
        f"{'case':34} {'variant':26} {'max err':>9} {'>2/255':>8} {'hit/miss':>8} {'NaN':>4}"
    )
    # by case, whichever process ran it first: the same table run after run
    for case, variant, max_err, beyond, hit_miss, nans in sorted(_accuracy_rows, key=_case):
        tr.write_line(
            f"{case:34} {variant:26} {max_err:9.2e} {beyond:8.3%} {hit_miss:8.3%} {nans:4d}"
        )
