"""The Alembic migrations build exactly the schema the code queries."""

from __future__ import annotations

import multiprocessing as mp

import sqlalchemy as sa
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext

from jobs.schema import metadata
from jobs.store import JobStore


def test_migrations_match_the_schema(store):
    with store.engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True})
        assert compare_metadata(ctx, metadata) == []
        assert ctx.get_current_revision() == "0009"


def test_sqlite_pragmas(store):
    if store.backend.name != "sqlite":
        return
    with store.engine.connect() as conn:
        pragma = lambda name: conn.exec_driver_sql(f"PRAGMA {name}").scalar()  # noqa: E731
        assert pragma("journal_mode") == "wal"
        assert pragma("foreign_keys") == 1
        assert pragma("busy_timeout") >= 1000
        assert pragma("synchronous") == 2  # FULL


def test_downgrade_and_upgrade_again(store_url):
    s = JobStore(store_url)
    s.run_alembic(command.downgrade, "base")
    assert "jobs" not in sa.inspect(s.engine).get_table_names()
    s.migrate()
    assert {"jobs", "job_claims", "workers", "images"} <= set(
        sa.inspect(s.engine).get_table_names()
    )
    s.close()


def test_migrating_twice_is_a_no_op(store_url):
    JobStore(store_url).close()
    with JobStore(store_url) as s:
        assert s.counts()["queued"] == 0


def _open(url: str, barrier) -> None:
    barrier.wait()
    JobStore(url).close()


def test_processes_starting_together_migrate_a_new_database_once(store_url):
    """``brass serve --workers N`` starts N+1 processes on a fresh data directory."""
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(4)
    procs = [ctx.Process(target=_open, args=(store_url, barrier)) for _ in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert [p.exitcode for p in procs] == [0, 0, 0, 0]
    with JobStore(store_url, migrate=False) as s, s.engine.connect() as conn:
        assert conn.exec_driver_sql("SELECT version_num FROM alembic_version").all() == [("0009",)]
