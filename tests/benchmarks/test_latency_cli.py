"""benchmarks.latency_cli's timed brass render process: its steps account for the whole."""

from __future__ import annotations

import json

from benchmarks.latency_cli import brass_phases, p95
from tests.conftest import EXAMPLES


def test_the_steps_of_a_timed_brass_render_add_up_to_the_process(tmp_path):
    doc = json.loads((EXAMPLES / "brass-sphere.json").read_text())
    doc["camera"].update(width=64, height=36)
    scene = tmp_path / "seed.json"
    scene.write_text(json.dumps(doc))
    # The first run compiles bytecode and PoCL's program (a fresh checkout has
    # neither cached), outside the timed steps; the second is the one checked.
    brass_phases(scene, tmp_path / "warm.png", tmp_path / "warm.json")
    out = tmp_path / "out.png"
    steps = brass_phases(scene, out, tmp_path / "report.json")
    assert out.exists()
    whole = steps.pop("whole process")
    assert all(v >= 0 for v in steps.values()), steps
    # What is not a step: the few statements that install the timers (and whatever
    # else the shared machine ran on this core just then).
    gap = whole - sum(steps.values())
    assert 0 <= gap < 0.005 + 0.05 * whole, (gap, whole, steps)


def test_p95_is_the_95th_percentile():
    assert p95([float(i) for i in range(1, 101)]) == 95.05
