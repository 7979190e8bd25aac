"""Worker tags as text: the rule and the parser, importing neither SQLAlchemy nor the
job store (``service.settings`` validates ``BRASS_WORKER_TAGS`` with them, and a
``brass render`` that reads the settings must not load the database modules).
:mod:`jobs.routing` re-exports them beside the SQL that matches tags."""

from __future__ import annotations

import re
from collections.abc import Iterable

__all__ = ["MAX_TAGS", "TAG", "parse_tags"]

TAG = re.compile(r"[a-z0-9][a-z0-9_.-]{0,31}")
"""A tag (and a label key): lowercase letters, digits, ``_ . -``; 1 to 32 characters."""
MAX_TAGS = 16


def parse_tags(
    values: str | Iterable[str] | None, *, what: str = "tags", split: bool = True
) -> tuple[str, ...]:
    """Tags (a string, or several; each comma-separated, spaces around ignored, unless
    ``split`` is False: then each value is one tag exactly) as a sorted tuple without
    repeats; ``ValueError`` naming the bad tag and the rule."""
    if values is None:
        return ()
    if isinstance(values, str):
        values = [values]
    tags = set(_items(values, split))
    for t in sorted(tags):
        if not TAG.fullmatch(t):
            raise ValueError(
                f"{what}: {t[:40]!r} is not a tag: use 1 to 32 of a-z 0-9 _ . - "
                "(starting with a letter or digit)"
            )
    if len(tags) > MAX_TAGS:
        raise ValueError(f"{what}: {len(tags)} tags, at most {MAX_TAGS}")
    return tuple(sorted(tags))


def _items(values: Iterable[str], split: bool) -> list[str]:
    if not split:
        return list(values)
    return [item.strip() for v in values for item in v.split(",") if item.strip()]
