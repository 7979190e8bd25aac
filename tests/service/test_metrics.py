"""``/metrics``: the exposition format as Prometheus parses it (a real app on a SQLite file)."""

from __future__ import annotations

from prometheus_client.parser import text_string_to_metric_families

from tests.service.test_api import submit


def scrape(api) -> tuple[dict[str, str], dict[tuple, float]]:
    """``(types, samples)``: each family's type by name, each sample's value by
    ``(sample name, sorted label items)``."""
    r = api.get("/metrics")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/plain; version=0.0.4")
    types, samples = {}, {}
    for family in text_string_to_metric_families(r.text):
        types[family.name] = family.type
        for s in family.samples:
            samples[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return types, samples


def complete(store, seconds: float, rays: int) -> None:
    claim = store.claim("w", lease_seconds=30)
    stats = {"render_seconds": seconds, "rays": rays}
    assert store.complete(claim.job.id, claim.attempt, stats=stats, image_key="k")


def test_metrics_names_types_and_values(api):
    store = api.app.state.store
    for _ in range(3):
        assert submit(api).status_code == 202
    complete(store, 0.02, 1000)
    complete(store, 0.3, 1000)
    types, samples = scrape(api)
    assert types == {
        "brass_build_info": "gauge",
        "brass_queue_depth": "gauge",
        "brass_jobs": "gauge",
        "brass_render_seconds": "histogram",
        "brass_rays": "counter",  # the parser drops the _total the text carries
        "brass_rays_per_second": "gauge",
        "brass_opencl_device_usable": "gauge",
    }
    assert samples[("brass_queue_depth", ())] == 1
    assert samples[("brass_jobs", (("state", "queued"),))] == 1
    assert samples[("brass_jobs", (("state", "succeeded"),))] == 2
    assert samples[("brass_render_seconds_bucket", (("le", "0.025"),))] == 1
    assert samples[("brass_render_seconds_bucket", (("le", "+Inf"),))] == 2
    assert samples[("brass_render_seconds_count", ())] == 2
    assert abs(samples[("brass_render_seconds_sum", ())] - 0.32) < 1e-9
    assert samples[("brass_rays_total", ())] == 2000
    assert abs(samples[("brass_rays_per_second", ())] - 2000 / 0.32) < 1e-6
    assert samples[("brass_opencl_device_usable", ())] == 1

    # counted once, however often scraped; a job finishing later is still found
    complete(store, 1.5, 500)
    _, samples = scrape(api)
    assert samples[("brass_render_seconds_count", ())] == 3
    assert samples[("brass_rays_total", ())] == 2500
    assert samples[("brass_queue_depth", ())] == 0


def test_counter_has_type_line_with_total_suffix_and_true_help(api):
    text = api.get("/metrics").text
    lines = text.splitlines()
    assert "# TYPE brass_rays_total counter" in lines
    (help_line,) = [line for line in lines if line.startswith("# HELP brass_rays_total ")]
    # what the renderer counts (kernels.render: width × height × spp), nothing more
    assert "Camera rays" in help_line and "not counted" in help_line
