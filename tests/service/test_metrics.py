"""/metrics through the Prometheus client: behind its own key, bounded label values, 500s counted."""

from __future__ import annotations

from fastapi.testclient import TestClient

from service.api import create_app
from tests.helpers.service import ADMIN_KEY, settings_for

METRICS_KEY = "mk-V7pQ2rLx9TzW4nHs8KcB3yFj6DgA5mEu"


def test_metrics_need_their_own_key_and_label_values_stay_bounded(tmp_path):
    app = create_app(settings_for(tmp_path / "service", metrics_key=METRICS_KEY))

    def boom() -> None:
        raise RuntimeError("a handler that fails")

    app.add_api_route("/boom", boom)
    with TestClient(app, raise_server_exceptions=False) as c:
        assert c.get("/metrics").status_code == 401
        assert c.get("/metrics", headers={"Authorization": f"Bearer {ADMIN_KEY}"}).status_code == 401
        for i in range(300):  # made-up methods and paths
            c.request(f"FOO{i}", f"/nowhere/{i}")
        assert c.get("/boom").status_code == 500
        r = c.get("/metrics", headers={"Authorization": f"Bearer {METRICS_KEY}"})
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
        text = r.text
        series = [line for line in text.splitlines() if line.startswith("facecodec_http_requests_total{")]
        assert len(series) <= 5, series  # 300 methods x 300 paths fold into "other" / "unmatched"
        assert 'method="other",route="unmatched"' in text
        assert 'route="/boom",status="500"' in text  # a handler that raised is counted as a 500
        assert "facecodec_build_queue_length 0.0" in text


def test_without_a_metrics_key_the_admin_key_reads_them(service):
    assert service.client.get("/metrics", headers=service.admin).status_code == 200
    tenant = service.tenant("acme")
    assert service.client.get("/metrics", headers=tenant).status_code == 401
