"""Logs an operator can use (issue 27, Required 1): one line per request (method, path, status,
duration, tenant, never the key), per build step (queued, started, stages, succeeded or failed
with the reason and duration), per room join, leave and rotation; text with a UTC timestamp and
the level, or one JSON object per line; no third-party start-up noise."""

from __future__ import annotations

import json
import logging

from transport.logs import configure_logging

from .test_api import ZIP, finished_job


def _messages(caplog, logger: str) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == logger]


def test_requests_builds_and_rooms_each_leave_a_line(service, enrolment_zip, caplog) -> None:
    caplog.set_level(logging.INFO, logger="facecodec")
    tenant = service.tenant("acme")
    key = tenant["Authorization"].split()[1]
    c = service.client
    c.post("/v1/speakers", json={"name": "alice"}, headers=tenant)
    job = c.post("/v1/speakers/alice/enrolments", content=enrolment_zip, headers={**tenant, **ZIP}).json()
    assert finished_job(c, tenant, job["id"])["state"] == "succeeded"
    assert c.get("/v1/speakers", headers={"Authorization": "Bearer wrong"}).status_code == 401
    c.post("/v1/rooms/standup/participants/dec-1", json={}, headers=tenant)
    c.delete("/v1/rooms/standup/participants/dec-1", headers=tenant)

    requests = [r.getMessage() for r in _messages(caplog, "facecodec.service.http")]
    assert any(
        m.startswith("POST /v1/speakers/alice/enrolments 202 ") and m.endswith(" ms") for m in requests
    )
    assert any(m.startswith("GET /v1/speakers 401 ") for m in requests)
    tenants = {r.tenant for r in _messages(caplog, "facecodec.service.http")}  # type: ignore[attr-defined]
    assert "acme" in tenants and "-" in tenants  # the wrong key's request names no tenant
    assert all(key not in r.getMessage() and key not in str(r.__dict__) for r in caplog.records)

    builds = [
        r.getMessage() for r in _messages(caplog, "facecodec.service.jobs") if job["id"] in r.getMessage()
    ]
    assert builds[0].endswith("queued (0 waiting)") or "queued" in builds[0]
    assert any("running" in m for m in builds) and any(": stage " in m for m in builds)
    assert any("succeeded in " in m and m.endswith(" s") for m in builds)
    rooms = [r.getMessage() for r in _messages(caplog, "facecodec.service.rooms")]
    assert any("acme/standup: dec-1 joined" in m for m in rooms)
    assert any("acme/standup: dec-1 left" in m for m in rooms)
    assert any("acme/standup: keys rotated, epoch 1" in m for m in rooms)


def test_text_lines_carry_a_timestamp_and_json_lines_parse(capsys) -> None:
    root = logging.getLogger()
    kept = (list(root.handlers), root.level)
    try:
        configure_logging("info", prefix="facecodec-encoder [demo-a]")
        logging.getLogger("facecodec.encoder").info("publishing")
        logging.getLogger("alembic.runtime.plugins").info("setup plugin alembic.autogenerate.schemas")
        text = capsys.readouterr().err.splitlines()
        assert len(text) == 1  # alembic's start-up lines are not the operator's
        stamp, level, rest = text[0].split(" ", 2)
        assert stamp.endswith("Z") and "T" in stamp and level == "INFO"
        assert rest == "facecodec-encoder [demo-a]: publishing"
        configure_logging("info", json_lines=True)
        logging.getLogger("facecodec.service.http").info(
            "GET /v1/speakers 200 1.0 ms", extra={"tenant": "acme"}
        )
        doc = json.loads(capsys.readouterr().err.splitlines()[-1])
        assert doc["level"] == "INFO" and doc["logger"] == "facecodec.service.http"
        assert (
            doc["message"].startswith("GET /v1/speakers")
            and doc["tenant"] == "acme"
            and doc["time"].endswith("Z")
        )
    finally:
        for handler in list(root.handlers):
            root.removeHandler(handler)
        for handler in kept[0]:
            root.addHandler(handler)
        root.setLevel(kept[1])
