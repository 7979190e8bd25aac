"""The accuracy report: every kernel-vs-reference comparison adds a row,
printed at the end of the run (share of pixels beyond 2/255 and more)."""

from __future__ import annotations

import pytest

_ROWS: list[tuple] = []


@pytest.fixture
def accuracy_report():
    def add(case: str, variant: str, max_err: float, beyond: float, hit_miss: float, nans: int):
        _ROWS.append((case, variant, max_err, beyond, hit_miss, nans))

    return add


def pytest_terminal_summary(terminalreporter):
    if not _ROWS:
        return
    tr = terminalreporter
    tr.section("kernel vs float64 reference")
    tr.write_line(
        f"{'case':34} {'variant':26} {'max err':>9} {'>2/255':>8} {'hit/miss':>8} {'NaN':>4}"
    )
    for case, variant, max_err, beyond, hit_miss, nans in _ROWS:
        tr.write_line(
            f"{case:34} {variant:26} {max_err:9.2e} {beyond:8.3%} {hit_miss:8.3%} {nans:4d}"
        )
