"""/docs (Swagger UI) and /redoc (ReDoc) load everything from the server itself: farms
run offline, so a page that reaches for a CDN is a blank page there.

The plain tests read the pages' HTML through the app; the browser tests open them in
Debian's headless chromium against a real ``brass serve`` and check every request the
page made (the DevTools performance log, which also lists requests that failed, and the
console, which names what the pages' Content-Security-Policy kept from being sent).
"""

from __future__ import annotations

import html.parser
import json
import os
import secrets
import shutil
import urllib.parse
from pathlib import Path

import pytest

PAGES = ("/docs", "/redoc")
STRONG = secrets.token_urlsafe(32)
CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
# Set to a folder (docs/img) to keep the browser tests' screenshots of the pages.
SHOTS_ENV = "BRASS_DOCS_SCREENSHOTS"


class _References(html.parser.HTMLParser):
    """The URLs a page's tags load (src, href) and the spec URL ReDoc reads."""

    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        for name, value in attrs:
            if name in ("src", "href", "spec-url") and value:
                self.urls.append(value)


def _references(page: str) -> list[str]:
    parser = _References()
    parser.feed(page)
    return parser.urls


def _script_urls(page: str) -> list[str]:
    """The URLs Swagger UI's inline script loads: ``url: '/openapi.json'``."""
    return [line.split("'")[1] for line in page.splitlines() if line.strip().startswith("url:")]


@pytest.mark.parametrize("page", PAGES)
def test_every_url_a_docs_page_references_is_served_here(api, page):
    r = api.get(page)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    urls = _references(r.text) + _script_urls(r.text)
    assert "/openapi.json" in urls, urls
    assert any(u.endswith(".js") for u in urls), urls
    for url in urls:
        parts = urllib.parse.urlsplit(url)
        assert not parts.scheme and not parts.netloc, f"{page} loads {url} from another host"
        assert parts.path.startswith("/"), url
        got = api.get(url)
        assert got.status_code == 200 and got.content, f"{page} references {url}: {got}"
    assert "http://" not in r.text and "https://" not in r.text
    policy = dict(d.strip().split(" ", 1) for d in r.headers["content-security-policy"].split(";"))
    assert policy["default-src"] == "'none'" and "http" not in str(policy), policy


def test_docs_assets_need_the_token_where_the_pages_do(make_api):
    api = make_api(host="0.0.0.0", token=STRONG, allowed_hosts=["localhost"])
    urls = [u for u in _references(api.get("/docs", headers=_bearer()).text) if u != "/docs"]
    assert urls
    for url in urls:
        assert api.get(url).status_code == 401, url
        assert api.get(url, headers=_bearer()).status_code == 200, url
    open_api = make_api(host="0.0.0.0", token=STRONG, allowed_hosts=["localhost"], open_ops=True)
    assert all(open_api.get(u).status_code == 200 for u in urls)


def _bearer() -> dict[str, str]:
    return {"Authorization": f"Bearer {STRONG}"}


# --- in a real browser


@pytest.fixture(scope="module")
def browser():
    """Headless chromium whose only reachable host is 127.0.0.1: every other name fails
    to resolve and no proxy is used, so a request elsewhere fails instead of hanging,
    and still shows in the performance log the tests read. Missing: skipped, as the
    PostgreSQL tests are, and under CI a failure."""
    if not (os.access(CHROMEDRIVER, os.X_OK) and os.access(CHROMIUM, os.X_OK)):
        why = (
            f"no {CHROMIUM} and {CHROMEDRIVER} for the docs pages' browser tests: "
            "bash scripts/install-system-deps --browser (scripts/test does)"
        )
        (pytest.fail if os.environ.get("CI") else pytest.skip)(why)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",  # root in CI and containers
        "--disable-dev-shm-usage",
        "--window-size=1280,800",
        "--no-proxy-server",
        "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
    ):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"performance": "ALL", "browser": "ALL"})
    # The driver from the package, never one selenium-manager would download.
    driver = webdriver.Chrome(options=options, service=Service(CHROMEDRIVER))
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


def _started(driver) -> dict[str, str]:
    """The URLs of the requests the page started since the log was last read, with
    their kind (Document, Script, Image, Fetch…)."""
    started = {}
    for entry in driver.get_log("performance"):
        message = json.loads(entry["message"])["message"]
        if message["method"] == "Network.requestWillBeSent":
            params = message["params"]
            started[params["request"]["url"]] = params.get("type", "")
    return started


def _blocked(driver) -> tuple[set[str], list[str]]:
    """The URLs the page's Content-Security-Policy kept the browser from sending (they
    are in the performance log all the same), and the console's other errors."""
    blocked, errors = set(), []
    for entry in driver.get_log("browser"):
        text = entry["message"]
        if entry["source"] == "security" and "Content Security Policy" in text:
            blocked.add(text.split("'")[1])  # Loading the image 'URL' violates …
        elif entry["level"] == "SEVERE":
            errors.append(text)
    return blocked, errors


def _open(driver, server, page: str, ready_css: str) -> tuple[list[str], dict[str, str]]:
    """Open ``page`` and wait until ``ready_css`` matches: the URLs the page requested
    from the network, and the {url: kind} of those the browser refused to send."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    _started(driver), _blocked(driver)  # what an earlier page left in the logs
    driver.get(server.url + page)
    WebDriverWait(driver, 60).until(ec.presence_of_element_located((By.CSS_SELECTOR, ready_css)))
    started = _started(driver)
    blocked, errors = _blocked(driver)
    assert not errors, f"{page}: {errors}"
    resources = driver.execute_script(
        "return performance.getEntriesByType('resource').map(e => e.name)"
    )
    sent = [url for url in [*started, *resources] if url not in blocked]
    return sent, {url: started.get(url, "") for url in blocked}


def _assert_all_local(server, page: str, urls: list[str]) -> None:
    assert any(u.endswith("/openapi.json") for u in urls), urls
    here = urllib.parse.urlsplit(server.url).netloc
    for url in urls:
        parts = urllib.parse.urlsplit(url)
        # data: and blob: URLs are the page's own bytes, not requests to a host
        assert parts.scheme in ("data", "blob") or parts.netloc == here, f"{page}: {url}"


def _screenshot(driver, page: str, tmp_path: Path) -> None:
    path = tmp_path / f"{page.strip('/')}.png"
    assert driver.save_screenshot(str(path))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    if os.environ.get(SHOTS_ENV):
        shutil.copy(path, Path(os.environ[SHOTS_ENV]) / f"{page.strip('/')}-page.png")


@pytest.mark.slow
def test_swagger_ui_renders_the_operations_offline(browser, server, tmp_path):
    ready = ".opblock-post [data-path='/v1/jobs']"
    urls, blocked = _open(browser, server, "/docs", ready)
    _assert_all_local(server, "/docs", urls)
    assert not blocked, blocked  # the page's policy refused nothing Swagger UI wanted
    shown = browser.execute_script(
        "return [...document.querySelectorAll('.opblock-summary-path')].map(e => e.dataset.path)"
    )
    paths = server.client().get("/openapi.json").json()["paths"]
    assert sorted(shown) == sorted(p for p, operations in paths.items() for _ in operations)
    _screenshot(browser, "/docs", tmp_path)


@pytest.mark.slow
def test_swagger_ui_try_it_out_calls_this_server(browser, server):
    """The page's policy lets Swagger UI's *Try it out* reach the API (connect-src)."""
    from selenium.webdriver.support.ui import WebDriverWait

    _open(browser, server, "/docs", ".opblock-get [data-path='/healthz']")
    block = browser.find_element("xpath", "//*[@data-path='/healthz']/ancestor::*[@id][1]")
    block.find_element("css selector", ".opblock-summary-control").click()
    WebDriverWait(browser, 30).until(lambda d: block.find_elements("css selector", ".try-out__btn"))
    block.find_element("css selector", ".try-out__btn").click()
    block.find_element("css selector", ".execute").click()
    status = ".live-responses-table tbody .response-col_status"
    WebDriverWait(browser, 30).until(lambda d: block.find_elements("css selector", status))
    assert block.find_element("css selector", status).text.strip() == "200"
    started, (blocked, errors) = _started(browser), _blocked(browser)
    assert f"{server.url}/healthz" in started and not blocked and not errors


@pytest.mark.slow
def test_redoc_renders_the_operations_offline(browser, server, tmp_path):
    urls, blocked = _open(browser, server, "/redoc", "[data-section-id*='operation/']")
    _assert_all_local(server, "/redoc", urls)
    # ReDoc's sidebar asks a CDN for its maker's logo; the policy stops it in the browser
    assert all(kind == "Image" for kind in blocked.values()), blocked
    text = browser.find_element("css selector", "redoc").text
    paths = server.client().get("/openapi.json").json()["paths"]
    assert paths and all(path in text for path in paths), text[:2000]
    sections = browser.find_elements("css selector", "[data-section-id*='operation/']")
    assert len(sections) >= sum(len(operations) for operations in paths.values())
    _screenshot(browser, "/redoc", tmp_path)
