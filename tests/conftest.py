"""Fixtures shared by every test package: paths and the OpenCL renderer."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
# The contract's example scenes live beside the checkout (../shared/scenes);
# examples/ holds the project's own copies, so tests run from a bare clone too.
SHARED_SCENES = ROOT.parent / "shared" / "scenes"


@pytest.fixture(scope="session")
def renderer():
    """One OpenCL context and queue on the PoCL CPU device for the whole run.

    A missing device is an error, not a skip: the kernel tests are the point.
    """
    from kernels.render import Renderer

    return Renderer()
