"""The debug view in a real browser: Playwright driving Debian's Chromium against a real server on 127.0.0.1."""

from __future__ import annotations

import io
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from PIL import Image

from index_builder.build import build_index
from tests.conftest import REPO
from tests.helpers import synthetic_scene, synthetic_torchscript, write_scenes
from tests.test_server import KEY, Server

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
ARTEFACTS = REPO / "artifacts"

pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="Chromium is not installed (apt-get install chromium); CI installs it"
)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    root = tmp_path_factory.mktemp("debug")
    net = synthetic_torchscript(root / "net")
    refs = root / "refs"
    write_scenes(refs, 6, "placeA", 0, 120, 160)
    write_scenes(refs, 6, "placeB", 40, 120, 160)
    index = build_index(refs, root / "index", str(net), "thumbnail", progress=False)
    srv = Server(index)
    yield srv
    srv.stop()


def wait_js(page: Any, expression: str, timeout_s: float) -> None:
    """Poll a JavaScript expression until it is true. (Playwright's wait_for_function evaluates a string
    inside the page, which the page's CSP rightly forbids; evaluate goes through the debugger protocol.)"""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if page.evaluate(expression):
            return
        time.sleep(0.1)
    raise AssertionError(f"not true within {timeout_s:g} s: {expression}")


def test_debug_page_upload_toggle_and_chart(server: Server, tmp_path: Path) -> None:
    playwright = pytest.importorskip("playwright.sync_api")
    query = tmp_path / "query.png"
    Image.fromarray(synthetic_scene(77, 120, 160)).save(query)
    with playwright.sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=CHROMIUM,
            headless=True,
            args=[
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
            ],
        )
        page = browser.new_page(viewport={"width": 1280, "height": 1000})
        requests: list[str] = []
        page.on("request", lambda r: requests.append(r.url))
        # the page runs under its own Content-Security-Policy: anything it blocks is logged here
        console: list[str] = []
        page.on("console", lambda m: console.append(m.text))
        page.goto(f"{server.url}/debug")
        page.fill("#key", KEY)
        page.click("#save-key")
        page.set_input_files("#file", str(query))
        page.fill("#place", "placeA")
        page.click("#upload button[type=submit]")
        wait_js(page, "document.body.dataset.loaded !== undefined", 30.0)
        assert "/debug/" in page.url
        # every neighbour thumbnail loaded (fetched with the key, shown from a blob)
        wait_js(page, "[...document.querySelectorAll('#strip img')].every(i => i.complete && i.naturalWidth > 0)", 20.0)
        assert page.locator("#strip img").count() == 6
        # the overlay toggle changes the canvas
        before = page.evaluate("document.getElementById('overlay').toDataURL()")
        page.click("#toggle")
        after = page.evaluate("document.getElementById('overlay').toDataURL()")
        assert before != after
        # one bar per class in the omega chart
        assert page.locator("#omega-chart .omega-bar").count() == 4
        assert page.locator("#verdict").inner_text().strip()
        # how its neighbours were found: a query of the references' own geometry, by its whole frame
        assert "neighbours retrieved by\tthe whole frame" in page.locator("#meta").inner_text()
        # the prior's weight per pixel is drawn at the image's size
        assert page.evaluate("[document.getElementById('weight').width, document.getElementById('weight').height]") == [
            160,
            120,
        ]
        ARTEFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTEFACTS / "debug-view.png"), full_page=True)
        browser.close()
    assert not [m for m in console if "Content Security Policy" in m], console
    # the key never travels in a URL
    assert requests and not any(KEY in u for u in requests)
    # the page is a shell: its data needs the key
    assert httpx.get(f"{server.url}/requests/whatever").status_code == 401


def test_debug_page_needs_no_network(server: Server) -> None:
    html = httpx.get(f"{server.url}/debug").text
    assert "<script src=" not in html and "http://" not in html.replace("http://www.w3.org/2000/svg", "")
    assert 'id="omega-chart"' in html and 'id="upload"' in html
    img = io.BytesIO()
    Image.fromarray(synthetic_scene(1, 120, 160)).save(img, format="PNG")
    r = httpx.post(
        f"{server.url}/segment",
        content=img.getvalue(),
        headers={"Content-Type": "image/png", "Authorization": f"Bearer {KEY}"},
    )
    rid = r.json()["request_id"]
    assert httpx.get(f"{server.url}/requests/{rid}", headers={"Authorization": "Bearer wrong"}).status_code == 401
    got = httpx.get(f"{server.url}/requests/{rid}/images/query.jpg", headers={"Authorization": f"Bearer {KEY}"})
    assert got.status_code == 200 and got.headers["content-type"] == "image/jpeg"
