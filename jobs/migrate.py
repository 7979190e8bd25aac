"""The Alembic plumbing: the job store's schema is created and upgraded by the
migrations in ``jobs/migrations``, run by :func:`migrate` from the store's
constructor.

Alembic announces each of its plugins at INFO ("setup plugin ...") when it is
imported; those lines are silenced (that one logger is set to WARNING before the
import). The migrations' own lines ("Running upgrade ...") and every warning and
error still show.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

logging.getLogger("alembic.runtime.plugins").setLevel(logging.WARNING)

from alembic import command  # noqa: E402 (after the logger's level is set)
from alembic.config import Config  # noqa: E402
from alembic.migration import MigrationContext  # noqa: E402
from alembic.script import ScriptDirectory  # noqa: E402

from jobs.db import Database  # noqa: E402

__all__ = ["MIGRATIONS", "migrate", "run_alembic"]

MIGRATIONS = Path(__file__).with_name("migrations")


def migrate(db: Database) -> None:
    """``alembic upgrade head``, serialised across processes; nothing (not even
    Alembic's logging) when the database is at head already."""
    db.run(lambda _: run_alembic(db, command.upgrade, "head", skip_at_head=True))


def run_alembic(
    db: Database, cmd: Callable[..., object], *args, skip_at_head: bool = False
) -> None:
    """Run an Alembic ``command`` (upgrade, downgrade, ...) on ``db``, in one write
    transaction holding the backend's migration lock."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    with db.write() as conn:
        db.backend.migration_lock(conn)
        if skip_at_head:
            head = ScriptDirectory.from_config(cfg).get_current_head()
            if MigrationContext.configure(conn).get_current_revision() == head:
                return
        cfg.attributes["connection"] = conn
        cmd(cfg, *args)
