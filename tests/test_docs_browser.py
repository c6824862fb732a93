"""The API docs (/docs) in a real browser with every request off this computer blocked.

Debian's chromium under Playwright opens ``/docs`` of the REST API on 127.0.0.1; every
request the page makes goes through ``page.route``: loopback ones are served, any other
host is recorded and aborted. The page must render every operation of the OpenAPI schema
from the installed Swagger UI assets, and attempt no outside request (a robot network
has no internet).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any
from urllib.parse import urlsplit

import pytest
import requests

from server.app.api.app import create_app
from server.app.auth import TokenGuard
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.sim.harness import CHROMIUM, chromium_browser, serve
from server.sim.synthetic import corridor_stream

LOOPBACK = {"127.0.0.1", "localhost", "[::1]", "::1"}

pytestmark = [
    pytest.mark.skipif(
        not CHROMIUM.exists(), reason="needs Debian's chromium: apt-get install -y chromium"
    ),
    pytest.mark.timeout(120),
]


@pytest.fixture(scope="module", params=[None, "docs-token"], ids=["open", "token-mode"])
def api_url(request: pytest.FixtureRequest) -> Iterator[str]:
    session = Session(ReplaySource(lambda: corridor_stream(5.0), speed=1.0))
    with serve(create_app(session, guard=TokenGuard(request.param))) as url:
        yield url
    session.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    with chromium_browser() as b:
        yield b


def test_docs_render_every_operation_with_no_outside_request(api_url: str, browser: Any) -> None:
    outside: list[str] = []
    served: list[str] = []

    def route(r: Any) -> None:
        url = r.request.url
        host = urlsplit(url).hostname or ""
        if urlsplit(url).scheme in ("http", "https") and host not in LOOPBACK:
            outside.append(url)
            r.abort()
        else:
            served.append(url)
            r.continue_()

    page = browser.new_page()
    try:
        page.route("**/*", route)
        page.goto(f"{api_url}/docs", wait_until="networkidle")
        spec = requests.get(f"{api_url}/openapi.json", timeout=5).json()
        operations = [(m, p) for p, ops in spec["paths"].items() for m in ops]
        assert len(operations) >= 11
        page.wait_for_selector(".opblock", timeout=30_000)
        shown = page.locator(".opblock").count()
        assert shown == len(operations), (shown, len(operations))
        for _, path in operations:
            assert page.locator(f".opblock-summary-path[data-path='{path}']").count() >= 1, path
        title = page.locator(".info .title").inner_text()
        assert "robotino-slam" in title
    finally:
        page.close()
    assert outside == [], outside
    assert any("/docs-assets/swagger-ui-bundle.js" in u for u in served)
    assert any(u.endswith("/openapi.json") for u in served)
