"""The interactive API docs work offline (issue 27, Required 2): ``/docs`` and ``/redoc`` load
their scripts from the service itself, never a CDN, and headless Chromium renders the operations
(FastAPI's defaults gave a blank page without the network)."""

from __future__ import annotations

import re

import pytest

from tests.helpers.browser import HeadlessChromium, find_chromium


def test_the_docs_pages_load_only_the_services_own_files(service) -> None:
    for page in ("/docs", "/redoc"):
        r = service.client.get(page)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        sources = re.findall(r'(?:src|href)="([^"]+)"', r.text)
        assert sources and all(s.startswith("/docs/assets/") for s in sources), sources
        assert "cdn" not in r.text.lower() and "googleapis" not in r.text
        for source in sources:
            asset = service.client.get(source)
            assert asset.status_code == 200 and len(asset.content) > 1000, source
    assert service.client.get("/docs/assets/nothing.js").status_code == 404


def test_headless_chromium_renders_the_operations_offline(start_service, tmp_path) -> None:
    browser = find_chromium()
    if browser is None:
        pytest.skip("Chromium is not installed (.ci/run installs Debian's chromium)")
    api, _, _ = start_service()
    page = HeadlessChromium(browser, tmp_path).dom(f"{api.url}/docs", budget_ms=8000)
    # Swagger UI drew one block per operation, with its path.
    assert page.count('class="opblock ') >= 10, page[-2000:]
    assert "/v1/speakers/{speaker}/enrolments" in page and "/v1/rooms/{room}/invitations" in page
