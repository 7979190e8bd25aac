"""The accuracy report: every kernel-vs-reference comparison adds a row, printed at
the end of the run (share of pixels beyond 2/255 and more) by tests/conftest.py."""

from __future__ import annotations

import pytest

from tests.conftest import ACCURACY_ROW


@pytest.fixture
def accuracy_report(request):
    """``add(case, variant, max_err, beyond, hit_miss, nans)``: a row of the report.

    The row rides on the test's report (``user_properties``), which pytest-xdist
    carries from the process that ran the test to the one that prints."""

    def add(case: str, variant: str, max_err: float, beyond: float, hit_miss: float, nans: int):
        row = (case, variant, float(max_err), float(beyond), float(hit_miss), int(nans))
        request.node.user_properties.append((ACCURACY_ROW, row))

    return add
