"""The dashboard at ``/``: its files come from the package under a strict policy,
the queue panel's numbers come from the job store, and in Debian's headless chromium
against a real ``brass serve`` (uvicorn, a worker process, SQLite) the page shows
submitted jobs finish with their thumbnails, a running job's live preview, cancels a
job, keeps a field being typed in through live redraws, lists the worker, and asks
for the token once without ever putting it in a URL.

``BRASS_SCREENSHOTS=docs/img`` keeps the browser tests' screenshots there.
"""

from __future__ import annotations

import html.parser
import os
import secrets
import shutil
import time
import urllib.parse
from datetime import UTC, datetime
from pathlib import Path

import pytest
from selenium.common.exceptions import StaleElementReferenceException

from tests.service.conftest import JSON, example, heavy_scene, wait_job
from tests.service.test_docs_pages import _blocked, _started, browser  # noqa: F401

STRONG = secrets.token_urlsafe(32)
SHOTS_ENV = "BRASS_SCREENSHOTS"


class _Refs(html.parser.HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []
        self.inline: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        values = dict(attrs)
        self.urls += [v for k, v in attrs if k in ("src", "href") and v and not v.startswith("#")]
        if tag == "script" and "src" not in values:
            self.inline.append(tag)
        self.inline += [f"{tag} {k}" for k, _ in attrs if k == "style" or k.startswith("on")]


def _policy(response) -> dict[str, str]:
    header = response.headers["content-security-policy"]
    return dict(d.strip().split(" ", 1) for d in header.split(";"))


def test_the_page_and_its_files_are_served_from_the_package_with_a_strict_policy(make_api):
    api = make_api(host="0.0.0.0", token=STRONG, allowed_hosts=["localhost"])
    page = api.get("/")  # no token: the page holds no data
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    refs = _Refs()
    refs.feed(page.text)
    assert not refs.inline, refs.inline  # the policy would refuse them
    assert sorted(refs.urls) == ["dashboard/app.css", "dashboard/app.js", "dashboard/icon.svg"]
    scripts = ["core.js", "jobs.js", "job.js", "workers.js"]  # app.js's imports
    assert all(f'from "./{name}"' in api.get("/dashboard/app.js").text for name in scripts[1:])
    for url in refs.urls + [f"dashboard/{name}" for name in scripts]:
        got = api.get("/" + url)
        assert got.status_code == 200 and got.content, url
        text = got.text.replace('xmlns="http://www.w3.org/2000/svg"', "")  # a name, not a URL
        assert "http://" not in text and "https://" not in text, url  # no CDN
        assert _policy(got) == _policy(page)
    policy = _policy(page)
    assert policy["default-src"] == "'none'" and policy["script-src"] == "'self'"
    assert policy["style-src"] == "'self'" and policy["img-src"] == "'self' blob:"
    assert policy["connect-src"] == "'self'"
    for name in ("index.html", "../main.py", "app.py", "%2e%2e%2fmain.py"):
        assert api.get(f"/dashboard/{name}").status_code == 404, name
    assert api.get("/v1/stats/queue").status_code == 401  # the data needs the token


def test_queue_stats_count_the_queue_and_the_last_hour_by_outcome(api):
    body = example("spheres-floor.json", 16, 12)
    ids = [api.post("/v1/jobs", json=body).json()["id"] for _ in range(3)]
    assert api.delete(f"/v1/jobs/{ids[0]}").status_code == 200
    stats = api.get("/v1/stats/queue").json()
    assert stats["depth"] == 2 and stats["running"] == 0
    assert stats["window_minutes"] == 60 == len(stats["finished"])
    assert stats["finished"][-1] == {"succeeded": 0, "failed": 0, "cancelled": 1}
    assert sum(sum(m.values()) for m in stats["finished"][:-1]) == 0
    assert stats["as_of"].endswith("Z")


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_queue_stats_put_each_finished_job_in_its_minute(backend, request, tmp_path):
    """On both job stores: a job finished 59 minutes and a bit ago is in the first
    bucket, one finished 60 minutes ago is outside the window, and each outcome counts
    where its job finished."""
    from jobs.store import JobStore
    from service.api.routes.dashboard import queue_stats
    from tests.jobs.conftest import FakeClock

    url = f"sqlite:///{tmp_path}/jobs.db"
    if backend == "postgresql":
        url = request.getfixturevalue("pg_schema_url")
    clock = FakeClock(datetime(2026, 12, 14, 12, 0, 30, tzinfo=UTC))
    with JobStore(url, clock=clock) as store:

        def submit() -> str:
            scene = {"camera": {"width": 8, "height": 8}}  # what the task plan reads
            job, _ = store.submit(scene, output_format="png", body_sha256="0" * 64, max_attempts=1)
            return job.id

        def at(minute: int, second: int) -> None:
            clock.t = datetime(2026, 12, 14, 12 + minute // 60, minute % 60, second, tzinfo=UTC)

        store.cancel(submit())  # at 12:00:30: the window (12:01..13:00) has moved past it
        at(1, 0)
        store.cancel(submit())  # the window's first minute
        at(59, 59)
        store.cancel(submit())  # its 59th
        at(60, 30)
        queued = submit()
        stats = queue_stats(store)  # at 13:00:30
    assert stats.depth == 1 and stats.running == 0 and queued
    assert stats.as_of == "2026-12-14T13:00:30.000Z"
    cancelled = [m["cancelled"] for m in stats.finished]
    assert len(cancelled) == 60 and cancelled[0] == 1 and cancelled[58] == 1
    assert sum(cancelled) == 2 and not any(m["succeeded"] + m["failed"] for m in stats.finished)


# --- in a real browser


@pytest.fixture(scope="module")
def long_doc(heavy_doc) -> dict:
    """About four times heavy_doc: running for several of the page's 2 s polls."""
    camera = heavy_doc["camera"]
    return heavy_scene(camera["width"] * 2, camera["height"] * 2)


def _wait(driver, condition, timeout: float = 90.0):
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(driver, timeout, poll_frequency=0.2).until(condition)


def _js(driver, script: str):
    return driver.execute_script(script)


def _fresh(action, tries: int = 20):
    """``action()``, again if a live redraw replaced an element it had found: a
    progress event may redraw the page between finding an element and using it."""
    for _ in range(tries - 1):
        try:
            return action()
        except StaleElementReferenceException:
            time.sleep(0.1)
    return action()


def _clicked(element):
    element.click()
    return element


def _text(within, selector: str) -> str:
    return within.find_element("css selector", selector).text


def _formats(driver) -> list[str]:
    """The job page's image download buttons' formats, in order."""
    return [b.get_attribute("data-format") for b in driver.find_elements("css selector", ".format")]


def _click(driver, element_id: str) -> None:
    _fresh(lambda: driver.find_element("id", element_id).click())


def _shot(driver, name: str, tmp_path: Path) -> None:
    path = tmp_path / f"{name}.png"
    assert driver.save_screenshot(str(path))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    if os.environ.get(SHOTS_ENV):
        shutil.copy(path, Path(os.environ[SHOTS_ENV]) / f"{name}.png")


# Routes the page probes for and does without (404) where this server has none yet.
PROBED = ("/v1/events - ", "/frames - ")


def _no_errors(driver) -> None:
    blocked, errors = _blocked(driver)
    errors = [e for e in errors if not (any(p in e for p in PROBED) and "404" in e)]
    assert not blocked and not errors, (blocked, errors)


def _submit(client, doc: dict, priority: int = 0) -> str:
    r = client.post("/v1/jobs", json=doc, headers=JSON, params={"priority": priority})
    assert r.status_code == 202, r.text
    return r.json()["id"]


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_jobs_finish_in_the_table_and_on_their_page_with_their_images(
    browser,  # noqa: F811
    server,
    long_doc,
    tmp_path,
):
    http = server.client()
    scenes = [("spheres-floor.json", 2), ("mirrors.json", 0), ("brass-sphere.json", 1)]
    docs = [example(name, 320, 240) for name, _ in scenes]
    ids = [_submit(http, doc, p) for doc, (_, p) in zip(docs, scenes, strict=True)]
    animation = _submit(
        http, {**example("brass-sphere.json", 64, 48), "frames": {"start": 1, "end": 3}}
    )
    ids.append(animation)  # its thumbnail is its last frame's preview
    _started(browser), _blocked(browser)
    browser.get(server.url + "/")
    for job_id in ids:
        row = f"tr[data-job-id='{job_id}'][data-status='succeeded']"
        _wait(browser, lambda d, row=row: d.find_elements("css selector", row))
    # every thumbnail loaded (from a blob: URL the page fetched with fetch())
    loaded = f"""return {ids!r}.map(id => {{
        const img = document.querySelector(`img[data-thumb="${{id}}"]`);
        return img && img.complete && img.naturalWidth > 0 && img.src.startsWith("blob:");
    }})"""
    _wait(browser, lambda d: all(_js(d, loaded)))
    frames = f"tr[data-job-id='{animation}'] td:nth-child(6)"
    assert _fresh(lambda: browser.find_element("css selector", frames).text) == "3 / 3"
    assert _js(browser, "return document.querySelector('#queue-finished').textContent") != "0"
    # sort by priority, highest first
    _js(browser, "document.querySelector(\"th[data-sort='priority']\").click()")
    first = "return document.querySelector('#jobs tbody tr').dataset.jobId"
    _wait(browser, lambda d: _js(d, first) == ids[0])
    # a running job's progress moves in the table; a cancelled one shows so
    running = _submit(http, long_doc, -1)
    cancelled = _submit(http, long_doc, -2)
    try:
        http.delete(f"/v1/jobs/{cancelled}")
        row = f"tr[data-job-id='{running}'][data-status='running']"
        _wait(browser, lambda d: d.find_elements("css selector", row))
        shown = f'return +document.querySelector("{row} progress")?.value'
        _wait(browser, lambda d: 0 < (_js(d, shown) or 0) < 1)
        _wait(
            browser,
            lambda d: d.find_elements(
                "css selector", f"tr[data-job-id='{cancelled}'][data-status='cancelled']"
            ),
        )
        _shot(browser, "dashboard-jobs", tmp_path)
    finally:
        http.delete(f"/v1/jobs/{running}")
    # the status filter asks the server for one status only; the text filter is local
    option = "#status-filter option[value='cancelled']"
    _fresh(lambda: browser.find_element("css selector", option).click())
    rows = "return [...document.querySelectorAll('#jobs tbody tr')].map(r => r.dataset.jobId)"
    _wait(browser, lambda d: _js(d, rows) == [running, cancelled])
    _fresh(lambda: browser.find_element("id", "text-filter").send_keys(cancelled[:10]))
    _wait(browser, lambda d: _js(d, rows) == [cancelled])

    job = wait_job(http, ids[0])
    browser.get(f"{server.url}/#/jobs/{ids[0]}")
    image = "const i = document.getElementById('job-image'); return !!i && i.naturalWidth"
    _wait(browser, lambda d: _js(d, image))
    assert _js(browser, image) == docs[0]["camera"]["width"]
    kernel = _fresh(lambda: _text(browser, "#job-stats tr[data-key='kernel'] td"))
    assert kernel == job["stats"]["kernel"]
    error = _fresh(lambda: _text(browser, "#job-stats tr[data-key='error'] td"))
    assert "of pixels beyond 2/255 of fp64 (95 % bound" in error  # stats.error, readable
    assert _fresh(lambda: _formats(browser)) == ["png", "exr", "tiff", "jpg"]
    assert not _fresh(lambda: browser.find_element("id", "retry").is_enabled())  # succeeded
    browser.set_window_size(1280, 1000)  # the whole page: the stats end with the kernel
    try:
        _shot(browser, "dashboard-job", tmp_path)
    finally:
        browser.set_window_size(1280, 800)
    # a many-frame job's page: its last frame (the preview, 1:1 at this size), the
    # frames table, and its sequence as archives or videos
    browser.get(f"{server.url}/#/jobs/{animation}")
    _wait(browser, lambda d: _js(d, image) == 64)
    _wait(browser, lambda d: len(d.find_elements("css selector", "#frames tbody tr")) == 3)
    assert _fresh(lambda: _formats(browser)) == ["png", "exr", "mp4", "webm"]
    _no_errors(browser)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_priority_cancel_and_retry_on_a_queued_jobs_page(browser, server, long_doc):  # noqa: F811
    """Cancel is on every server; PATCH priority and retry (api.md Revision 2) are
    checked to work where the server has them, and to be reported missing where not."""
    http = server.client()
    paths = http.get("/openapi.json").json()["paths"]
    has_patch = "patch" in paths["/v1/jobs/{job_id}"]
    has_retry = "post" in paths.get("/v1/jobs/{job_id}/retry", {})
    running = _submit(http, long_doc)
    queued = _submit(http, long_doc)
    message = "return document.getElementById('message').textContent"
    status = "return document.getElementById('job-status')?.textContent"
    try:
        browser.get(f"{server.url}/#/jobs/{queued}")
        _wait(browser, lambda d: d.find_elements("css selector", "#job[data-status='queued']"))

        def set_priority():
            field = browser.find_element("id", "priority-input")
            field.clear()
            field.send_keys("7")
            browser.find_element("id", "set-priority").click()

        _fresh(set_priority)
        if has_patch:
            _wait(browser, lambda d: http.get(f"/v1/jobs/{queued}").json()["priority"] == 7)
        else:
            _wait(browser, lambda d: "not available on this server (405)" in _js(d, message))
            assert http.get(f"/v1/jobs/{queued}").json()["priority"] == 0

        _click(browser, "cancel")
        _wait(browser, lambda d: _js(d, status) == "cancelled")
        assert http.get(f"/v1/jobs/{queued}").json()["status"] == "cancelled"
        assert not _fresh(lambda: browser.find_element("id", "cancel").is_enabled())
        assert not _fresh(lambda: browser.find_element("id", "set-priority").is_enabled())

        _click(browser, "retry")
        if has_retry:
            _wait(browser, lambda d: _js(d, status) == "queued")
            assert http.get(f"/v1/jobs/{queued}").json()["status"] == "queued"
        else:
            _wait(browser, lambda d: "not available on this server (404)" in _js(d, message))
            assert http.get(f"/v1/jobs/{queued}").json()["status"] == "cancelled"
    finally:
        http.delete(f"/v1/jobs/{running}")
        http.delete(f"/v1/jobs/{queued}")
    blocked, errors = _blocked(browser)
    missing = [e for e in errors if "/retry - " in e or f"/v1/jobs/{queued} - " in e]
    assert not blocked and len(missing) == (not has_patch) + (not has_retry), errors


def _preview_rows(text: str) -> tuple[int, int]:
    """``(done, total)`` of the page's "... 136 of 370 preview rows rendered"."""
    words = text.split(": ")[-1].split()
    return (int(words[0]), int(words[2])) if len(words) > 2 and words[1] == "of" else (0, 0)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_rendering_jobs_page_shows_the_rows_so_far_and_leaves_a_typed_field_alone(
    browser,  # noqa: F811
    server,
    long_doc,
    tmp_path,
):
    """The live preview fills in band by band while the job renders (the worker
    writes it with its heartbeats); the page redraws on every progress event, and
    the priority being typed keeps its focus and its text through those redraws."""
    http = server.client()
    running = _submit(http, long_doc)
    rows = "return document.getElementById('preview-rows')?.textContent || ''"
    preview = """const i = document.getElementById('job-preview');
        return i && i.complete && i.src.startsWith('blob:') ? i.naturalWidth : 0"""
    try:
        browser.get(f"{server.url}/#/jobs/{running}")
        _wait(browser, lambda d: d.find_elements("css selector", "#job[data-status='running']"))

        def partly(d) -> bool:
            done, total = _preview_rows(_js(d, rows))
            return _js(d, preview) > 0 and 0 < done < total

        _wait(browser, partly)
        width = long_doc["camera"]["width"]
        assert _js(browser, preview) == -(
            -width // -(-max(width, long_doc["camera"]["height"]) // 512)
        )
        # Type a priority and leave it unsent while the page redraws around it.
        # Until it has the focus, a redraw may replace the field.
        field = _fresh(lambda: _clicked(browser.find_element("id", "priority-input")))
        field.send_keys("\b\b\b12")
        bar = "return document.querySelector('#job progress').value"
        before = _js(browser, bar)
        _wait(browser, lambda d: _js(d, bar) != before)  # redrawn by a progress event
        _wait(browser, lambda d: _js(d, bar) != before and _js(d, rows) != "")
        typed = "return [document.activeElement.id, document.activeElement.value]"
        assert _js(browser, typed) == ["priority-input", "12"]
        assert browser.find_element("id", "priority-input") == field  # the same element
        _click(browser, "set-priority")
        _wait(browser, lambda d: http.get(f"/v1/jobs/{running}").json()["priority"] == 12)
    finally:
        http.delete(f"/v1/jobs/{running}")
    _no_errors(browser)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_tiled_jobs_tiles_appear_on_its_page_as_two_workers_finish_them(
    browser,  # noqa: F811
    start_server,
    long_doc,
    tmp_path,
):
    """Two workers render a tiled frame (tiles of 32 rows): the page's preview fills
    in tile by tile while the job runs, as the preview route reports."""
    server = start_server(tmp_path / "tiled", workers=2, env={"BRASS_FRAME_TILE_ROWS": "32"})
    http = server.client()
    r = http.post("/v1/jobs", json=long_doc, headers=JSON, params={"tiled": "true"})
    assert r.status_code == 202, r.text
    job = r.json()["id"]
    rows = "return document.getElementById('preview-rows')?.textContent || ''"
    try:
        browser.get(f"{server.url}/#/jobs/{job}")
        s = -(-max(long_doc["camera"]["width"], long_doc["camera"]["height"]) // 512)
        tile = -(-32 // s)  # preview rows of one tile, about

        def tiles_so_far(d) -> bool:
            done, total = _preview_rows(_js(d, rows))
            return 2 * tile < done < total

        _wait(browser, tiles_so_far)
        assert http.get(f"/v1/jobs/{job}").json()["status"] == "running"
        _shot(browser, "dashboard-preview", tmp_path)
    finally:
        http.delete(f"/v1/jobs/{job}")
    _no_errors(browser)
    # This server stops after the test: leave its page, whose polls would fail then
    browser.get("about:blank")
    _blocked(browser)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_workers_page_lists_the_workers_and_marks_a_lost_one(
    browser,  # noqa: F811
    server,
    start_worker,
    tmp_path,
):
    """A second worker on the server's SQLite file, killed: silent past its lease
    (3 s here), it is shown lost beside the server's own, active worker."""
    http = server.client()
    wait_job(http, _submit(http, example("spheres-floor.json", 32, 24)))
    (worker,) = http.get("/v1/workers", params={"state": "active"}).json()["workers"]
    database = f"sqlite:///{(server.data_dir / 'brass.db').resolve()}"
    doomed = start_worker(database, tmp_path / "doomed")
    deadline = time.monotonic() + 60
    while len(http.get("/v1/workers", params={"state": "active"}).json()["workers"]) < 2:
        assert time.monotonic() < deadline and doomed.proc.poll() is None, doomed.output()
        time.sleep(0.2)
    doomed.proc.kill()
    doomed.proc.wait()
    browser.get(f"{server.url}/#/workers")
    row = f"tr[data-worker-id='{worker['id']}'][data-state='active']"
    _wait(browser, lambda d: d.find_elements("css selector", row))
    cells = _fresh(lambda: [c.text for c in browser.find_elements("css selector", f"{row} td")])
    assert cells[1] == worker["host"] and cells[2] == (worker["device"] or "—")
    assert int(cells[6]) >= 1 and cells[7].endswith("s ago")
    _wait(browser, lambda d: d.find_elements("css selector", "tr.lost[data-state='lost']"))

    def lost_row():
        (marked,) = browser.find_elements("css selector", "tr[data-state='lost']")
        return marked.get_attribute("data-worker-id"), _text(marked, ".state-lost")

    worker_id, state = _fresh(lost_row)
    assert f":{doomed.proc.pid}:" in worker_id and state == "LOST"
    _shot(browser, "dashboard-workers", tmp_path)
    _no_errors(browser)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_token_is_asked_once_kept_in_session_storage_and_never_in_a_url(
    browser,  # noqa: F811
    start_server,
    tmp_path,
):
    server = start_server(tmp_path / "secured", token=STRONG, args=("--access-log",))
    http = server.client()
    job_id = _submit(http, example("spheres-floor.json", 48, 36))
    wait_job(http, job_id)
    _started(browser), _blocked(browser)
    browser.get(server.url + "/")
    _wait(browser, lambda d: d.find_element("id", "token-panel").is_displayed())
    browser.find_element("id", "token-input").send_keys(STRONG)
    browser.find_element("id", "token-submit").click()
    thumb = f"const i = document.querySelector('img[data-thumb=\"{job_id}\"]'); return !!i && i.naturalWidth"
    _wait(browser, lambda d: _js(d, thumb))
    assert _js(browser, "return sessionStorage.getItem('brass.token')") == STRONG
    assert not browser.find_element("id", "token-panel").is_displayed()
    # a reload and another page: the token is not asked again
    browser.get(f"{server.url}/#/workers")
    browser.refresh()
    _wait(browser, lambda d: d.find_elements("css selector", "#workers tbody tr[data-worker-id]"))
    assert not browser.find_element("id", "token-panel").is_displayed()
    time.sleep(1)  # a poll or two more
    urls = [
        *_started(browser),
        *_js(browser, "return performance.getEntriesByType('resource').map(e => e.name)"),
    ]
    assert any("/v1/jobs" in u for u in urls) and any("/v1/workers" in u for u in urls)
    quoted = urllib.parse.quote(STRONG, safe="")
    assert not [u for u in urls if STRONG in u or quoted in u]
    log = server.output()  # uvicorn's access log: every request line the server saw
    assert STRONG not in log and quoted not in log
    assert '"GET /v1/workers HTTP/1.1" 200' in log
    assert '"GET /v1/jobs?limit=100 HTTP/1.1" 401' in log  # the page's first, tokenless try
