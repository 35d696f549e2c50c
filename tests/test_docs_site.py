"""The documentation site builds strictly and works in a real browser (issue 25, point 2).

The site (mkdocs.yml) is built with ``mkdocs build --strict`` into a temporary folder, served on
localhost by ``http.server`` in a thread, and driven through selenium in Debian's headless
chromium (``/usr/bin/chromium``, ``/usr/bin/chromedriver``; the README's test command installs
them): every page reachable from the home page loads without a JavaScript error, every internal
link (and its ``#anchor``) resolves, and the search box finds a term. Material's search runs in a
web worker, which works over http (not from file://)."""

from __future__ import annotations

import functools
import http.server
import os
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urldefrag, urlparse

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)
SEARCH_TERM = "surgery"
# the pages every build must have: the home page (README.md), a how-to, the generated references
# and a results file the hook pulls in
EXPECTED = (
    "index.html",
    "pytorch/index.html",
    "commands/index.html",
    "api/index.html",
    "experiments/RESULTS/index.html",
)

pytestmark = [
    pytest.mark.xdist_group("docs_site"),  # one worker builds the site once
    pytest.mark.filterwarnings("ignore::DeprecationWarning"),
]


def build(out: Path) -> subprocess.CompletedProcess[str]:
    env = {
        **os.environ,
        "NO_MKDOCS_2_WARNING": "1",
        "PYTHONPATH": os.pathsep.join(
            [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        ),
    }
    return subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"), "-d", str(out)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import mkdocs  # noqa: F401  (the docs extra: a missing one fails here, it never skips)
    out = tmp_path_factory.mktemp("site")
    start = time.process_time(), time.perf_counter()
    r = build(out)
    # shown by `pytest -rP`: the wall time depends on the machine's load
    print(f"mkdocs build --strict: {time.perf_counter() - start[1]:.1f} s wall")
    assert r.returncode == 0, f"mkdocs build --strict failed:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}"
    return out


def test_site_builds_strictly(site):
    missing = [p for p in EXPECTED if not (site / p).is_file()]
    assert missing == []
    commands = (site / "commands/index.html").read_text()
    for prog in ("onnx-surgery inspect", "onnx-surgery annotate", "onnx-surgery verify"):
        assert f"usage: {prog}" in commands  # every subcommand's --help, from the parsers
    api = (site / "api/index.html").read_text()
    assert 'id="onnx_surgery.api.surgery"' in api and 'id="converters.torch.export"' in api


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:
        pass


class _Server(http.server.ThreadingHTTPServer):
    def handle_error(self, request: object, client_address: object) -> None:
        """A browser that drops a connection it no longer needs is not an error."""
        if not isinstance(sys.exc_info()[1], ConnectionError):
            super().handle_error(request, client_address)


@pytest.fixture(scope="module")
def served(site: Path) -> Iterator[str]:
    server = _Server(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(site)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory):
    from selenium import webdriver  # the docs extra
    # a missing browser fails the test, it never skips it: the README's test command installs both
    assert CHROMIUM.exists() and CHROMEDRIVER.exists(), (
        "Debian's chromium and chromium-driver are not installed: apt-get install -y chromium chromium-driver"
    )
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('chromium')}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=options, service=webdriver.ChromeService(executable_path=str(CHROMEDRIVER)))
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()


def _status(url: str) -> int:
    try:
        with urllib.request.urlopen(url, timeout=30) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code


def _page(url: str) -> str:
    """The page a link points to, without its anchor: a folder's index.html."""
    return urldefrag(url)[0]


SNAPSHOT = """
if (document.readyState !== 'complete') { return null; }
return [Array.from(document.querySelectorAll('[id]'), e => e.id),
        Array.from(document.querySelectorAll('a[href]'), a => a.href)];
"""


def _snapshot(browser, url: str, wait: float = 60.0) -> tuple[list[str], list[str]]:
    deadline = time.monotonic() + wait
    while (got := browser.execute_script(SNAPSHOT)) is None:
        assert time.monotonic() < deadline, f"{url} did not finish loading in {wait:.0f} s"
        time.sleep(0.05)
    return got[0], got[1]


def test_every_page_loads_and_every_link_resolves(browser, served):
    start = time.perf_counter()
    seen: dict[str, set[str]] = {}  # page -> the ids of its elements
    todo, errors, broken, anchors = [served], [], [], []
    links: list[tuple[str, str]] = []  # (page, link)
    while todo:
        url = todo.pop()
        if url in seen:
            continue
        browser.get(url)
        # the ids and the links of one and the same document, read at once once it has loaded (read
        # apart, on a loaded machine, a page's own table of contents could be read before its headings)
        ids, hrefs = _snapshot(browser, url)
        seen[url] = set(ids)
        errors += [f"{url}: {e['message']}" for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        for href in hrefs:
            if urlparse(href).netloc != urlparse(served).netloc:
                continue  # an external link: not followed (no network)
            links.append((url, href))
            target = _page(href)
            if target not in seen and target not in todo:
                if _status(target) != 200:
                    broken.append(f"{url} -> {href}")
                    seen[target] = set()
                elif target.endswith("/") or target.endswith(".html"):
                    todo.append(target)
    for page, href in links:
        frag = urldefrag(href)[1]
        if frag and _page(href) in seen and seen[_page(href)] and frag not in seen[_page(href)]:
            anchors.append(f"{page} -> {href}")
    print(f"{len(seen)} pages, {len(links)} internal links: {time.perf_counter() - start:.1f} s wall")
    assert broken == [], "links to nothing:\n" + "\n".join(sorted(set(broken)))
    assert anchors == [], "links to a missing #anchor:\n" + "\n".join(sorted(set(anchors)))
    assert errors == [], "JavaScript errors:\n" + "\n".join(errors)
    assert len(seen) >= len(EXPECTED)


def test_search_finds_a_term(browser, served):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    browser.get(served)
    browser.find_element(By.CSS_SELECTOR, "label[for='__search']").click()
    box = WebDriverWait(browser, 30).until(ec.element_to_be_clickable((By.CSS_SELECTOR, "input.md-search__input")))
    box.send_keys(SEARCH_TERM)
    from selenium.common.exceptions import StaleElementReferenceException

    def first_hit(d):  # the results list re-renders as the search index loads: read it in one go
        items = d.find_elements(By.CSS_SELECTOR, ".md-search-result__item")
        return items[0].text.lower() if items else False

    first = WebDriverWait(browser, 60, ignored_exceptions=[StaleElementReferenceException]).until(first_hit)
    assert SEARCH_TERM in first
