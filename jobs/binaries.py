"""Compiled OpenCL program binaries in the job store (the ``program_binaries`` table).

:class:`ProgramBinaries` is the :class:`kernels.program.BinaryStore` a worker hands to
:func:`kernels.program.use_binary_store`: a program one host compiled is loaded by every
other host whose device and driver are the same (the key says so, see
:class:`kernels.program.ProgramKey`), instead of being compiled there again. Rows are
inserted once (a concurrent insert of the same key keeps the first) and checked
against their ``sha256`` by :mod:`kernels.program` before use; one that fails the
check is deleted (:meth:`ProgramBinaries.discard`) and stored again by the next build.

Bounds: a binary over ``max_bytes`` is not stored (the host keeps its own copy), and
at most ``max_rows`` rows are kept, the oldest deleted first when an insert passes it.
"""

from __future__ import annotations

import hashlib
import logging
from typing import TYPE_CHECKING

import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError

from jobs.db import Database
from jobs.schema import program_binaries as binaries_t

if TYPE_CHECKING:  # no pyopencl for those that only read the table
    from kernels.program import ProgramKey

__all__ = ["DEFAULT_MAX_BYTES", "DEFAULT_MAX_ROWS", "ProgramBinaries"]

log = logging.getLogger("brass.binaries")

DEFAULT_MAX_BYTES = 16 << 20
DEFAULT_MAX_ROWS = 1000


class ProgramBinaries:
    """Program binaries in ``store``'s database (a JobStore or its Database)."""

    def __init__(
        self, store, *, max_bytes: int = DEFAULT_MAX_BYTES, max_rows: int = DEFAULT_MAX_ROWS
    ):
        self.db: Database = store if isinstance(store, Database) else store.db
        self.max_bytes = int(max_bytes)
        self.max_rows = int(max_rows)

    def fetch(self, key: str) -> tuple[bytes, str] | None:
        """``(binary, recorded sha256)`` stored under ``key``, or None."""
        t = binaries_t.c
        rows = self.db.all(sa.select(t.binary, t.sha256).where(t.key == key))
        return (bytes(rows[0][0]), rows[0][1]) if rows else None

    def put(self, pkey: ProgramKey, binary: bytes) -> bool:
        """Store ``binary`` under ``pkey.key`` unless a row is there; whether it was
        stored (False too when it is over ``max_bytes``)."""
        if len(binary) > self.max_bytes:
            log.info(
                "program binary %s is %d bytes, over max_program_binary_bytes (%d): not shared",
                pkey.key, len(binary), self.max_bytes,
            )  # fmt: skip
            return False
        row = {
            "key": pkey.key,
            "device": pkey.device[:255],
            "driver": pkey.driver,
            "source_sha256": pkey.source_sha256,
            "options": pkey.options,
            "binary": binary,
            "sha256": hashlib.sha256(binary).hexdigest(),
        }

        def insert(_):
            with self.db.write() as conn:
                t = binaries_t
                if conn.execute(sa.select(t.c.key).where(t.c.key == pkey.key)).first():
                    return False
                conn.execute(t.insert().values(**row, created=self.db.now(conn)))
                self._trim(conn)
                return True

        try:
            return self.db.run(insert)
        except IntegrityError:  # another host inserted it between the read and ours
            return False

    def _trim(self, conn) -> None:
        """Delete the oldest rows beyond ``max_rows``."""
        t = binaries_t.c
        count = conn.execute(sa.select(sa.func.count()).select_from(binaries_t)).scalar_one()
        if count <= self.max_rows:
            return
        oldest = sa.select(t.key).order_by(t.created, t.key).limit(count - self.max_rows)
        keys = [k for (k,) in conn.execute(oldest)]
        conn.execute(binaries_t.delete().where(t.key.in_(keys)))

    def discard(self, key: str) -> None:
        """Delete the row under ``key`` (a binary that failed its check)."""

        def delete(_):
            with self.db.write() as conn:
                conn.execute(binaries_t.delete().where(binaries_t.c.key == key))

        self.db.run(delete)

    def keys(self) -> list[str]:
        return [k for (k,) in self.db.all(sa.select(binaries_t.c.key).order_by(binaries_t.c.key))]
