"""The worker's error estimate and error budget (kernels/error_budget.py), real kernel and store."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.hard_cases import case_scene
from benchmarks.scenes import brass_sphere
from jobs.models import JobStatus
from jobs.store import JobStore
from jobs.worker import Worker
from kernels.error_estimate import EstimateSettings, with_error_options
from kernels.image import read_image
from tests.jobs.helpers import submit, tiny_scene

# 320 x 240: a grid of 1200 pixels, so a clean image's 95 % bound is about 0.003;
# "telephoto 1e4" (hit points 10^4 from the camera) flips about 0.5 % of its pixels
# at silhouettes in fp32, bound about 0.01 (docs/accuracy.md, "Error estimate").
WIDTH, HEIGHT = 320, 240
BUDGET = 0.005


@pytest.fixture
def live_store(store_url):
    s = JobStore(store_url)
    yield s
    s.close()


def run_one(store, images, renderer, doc: dict, **kw):
    job = submit(store, doc)
    assert Worker(store, images, renderer=renderer, worker_id="w-err", **kw).run_once()
    done = store.get(job.id)
    assert done.status is JobStatus.SUCCEEDED, done.error
    return done


def doc_of(scene, max_error=None) -> dict:
    return with_error_options(scene, max_error).model_dump(mode="json")


def test_every_fp32_job_reports_its_error(live_store, images, renderer):
    job = run_one(live_store, images, renderer, tiny_scene(64, 48))
    error = job.stats["error"]
    assert error["reference"] is False and error["sample"] > 48
    assert error["bad_share"] <= error["bad_share_upper95"] <= 1
    assert error["seconds"] > 0 and error["max_diff"] < 2 / 255
    assert job.stats["precision"] == "fp32"
    assert job.stats["precision_reason"] == "the scene asks for fp32"


def test_an_fp64_job_is_its_own_reference(live_store, images, renderer):
    doc = tiny_scene(32, 24, render={"precision": "fp64"})
    job = run_one(live_store, images, renderer, doc)
    assert job.stats["error"] == {"reference": True}
    assert job.stats["precision"] == "fp64"


def test_the_estimate_can_be_turned_off(live_store, images, renderer):
    off = run_one(live_store, images, renderer, tiny_scene(32, 24), error_estimate=None)
    assert "error" not in off.stats and off.stats["precision"] == "fp32"
    doc = tiny_scene(32, 24, render={"error_estimate": False})
    assert "error" not in run_one(live_store, images, renderer, doc).stats
    # a budget needs the estimate: it is taken anyway
    budgeted = run_one(live_store, images, renderer, doc_of(brass_sphere(32, 24), 1.0),
                       error_estimate=None)  # fmt: skip
    assert budgeted.stats["error"]["sample"] > 0


def test_the_seed_scene_stays_fp32_under_the_budget(live_store, images, renderer):
    job = run_one(live_store, images, renderer, doc_of(brass_sphere(WIDTH, HEIGHT), BUDGET))
    assert job.stats["precision"] == "fp32"
    assert job.stats["error"]["bad_share_upper95"] <= BUDGET
    assert "within max_error 0.005" in job.stats["precision_reason"]


def test_a_far_from_origin_case_escalates_to_fp64(live_store, images, renderer):
    scene = case_scene("telephoto 1e4", WIDTH, HEIGHT)
    job = run_one(live_store, images, renderer, doc_of(scene, BUDGET))
    stats = job.stats
    assert stats["precision"] == "fp64" and stats["precision_reason"].startswith("escalated")
    fp32 = stats["error"]["fp32"]
    assert stats["error"]["reference"] is True and fp32["bad_share_upper95"] > BUDGET
    assert stats["kernel"].endswith("fp64") and stats["fp32_render_seconds"] > 0
    # the stored image is the fp64 render's
    fp64 = renderer.render(case_scene("telephoto 1e4", WIDTH, HEIGHT, "fp64")).image
    stored, _ = read_image(images.path(job.image_key))
    assert np.array_equal(stored, fp64)


def test_the_budget_escalates_exactly_above_the_bound(live_store, images, renderer):
    """The same job at a budget equal to its bound stays fp32; a hair below, fp64."""
    scene = case_scene("telephoto 1e4", WIDTH, HEIGHT)
    first = run_one(live_store, images, renderer, doc_of(scene, 1.0))
    bound = first.stats["error"]["bad_share_upper95"]
    assert first.stats["precision"] == "fp32" and bound > BUDGET
    at = run_one(live_store, images, renderer, doc_of(scene, bound))
    assert at.stats["precision"] == "fp32" and at.stats["error"]["bad_share_upper95"] == bound
    below = run_one(live_store, images, renderer, doc_of(scene, bound * (1 - 1e-9)))
    assert below.stats["precision"] == "fp64"


def test_estimate_settings_reach_the_worker(live_store, images, renderer):
    job = run_one(live_store, images, renderer, tiny_scene(64, 64),
                  error_estimate=EstimateSettings(block=16, edge_cap=0))  # fmt: skip
    rest = job.stats["error"]["strata"]["rest"]
    assert job.stats["error"]["strata"]["edge"]["sample"] == 0
    assert rest["sample"] <= 16  # one per 16 x 16 block of 64 x 64, minus edge blocks
