"""The service under test: its settings, an OpenAPI-checked client, the admin key."""

from __future__ import annotations

import json
import re
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import jsonschema
from fastapi.testclient import TestClient

from service.settings import ServiceSettings

ADMIN_KEY = "tk-Jq8vR2mXw7LpZ4sKd9TbN6yHc3FgA5eU"


class CheckedClient(TestClient):
    """A TestClient that checks every response against the app's OpenAPI document: its status
    is declared for the route and method, and a JSON body validates against the declared schema
    (issue 16: the document declares every response the service can give)."""

    def __init__(self, app, **kwargs) -> None:
        super().__init__(app, **kwargs)
        self._spec = app.openapi()
        self._routes = [
            (re.compile("^" + re.sub(r"\{[^/]+\}", "[^/]+", path) + "$"), path)
            for path in self._spec["paths"]
        ]
        self.event_hooks["response"].append(self._check)
        self.checked = 0
        self.problems: list[str] = []  # what did not match (kept apart for the fuzz tests)
        self.strict = True  # raise at once (tests) or only record (fuzzing, see test_fuzz.py)

    def _check(self, response) -> None:
        request = response.request
        path = request.url.path
        template = next((t for pattern, t in self._routes if pattern.match(path)), None)
        operation = None if template is None else self._spec["paths"][template].get(request.method.lower())
        if operation is None:
            return  # no such route or method: FastAPI's own 404/405, not an operation of ours
        status = str(response.status_code)
        declared = operation["responses"]
        problem = None
        if status not in declared:
            problem = f"{request.method} {template} answered {status}, not declared: {sorted(declared)}"
        else:
            content = declared[status].get("content", {})
            is_json = response.headers.get("content-type", "").startswith("application/json")
            if "application/json" in content and is_json:
                response.read()
                schema = dict(content["application/json"]["schema"])
                schema["components"] = self._spec.get("components", {})
                try:
                    jsonschema.Draft202012Validator(schema).validate(response.json())
                except jsonschema.ValidationError as exc:
                    problem = f"{request.method} {template} {status}: body does not match: {exc.message}"
        if problem is not None:
            self.problems.append(problem)
            if self.strict:
                raise AssertionError(problem)
        self.checked += 1


@dataclass
class Service:
    client: TestClient
    data_dir: Path
    admin: dict[str, str]
    _senders: dict[tuple[str, str], dict[str, str]] = field(default_factory=dict)

    def sender(self, tenant: dict[str, str], speaker: str) -> dict[str, str]:
        """The headers of ``speaker``'s own key (the speaker and the key made at the first call,
        with ``tenant``'s key): what its encoder joins rooms with."""
        cached = (tenant["Authorization"], speaker)
        if cached not in self._senders:
            r = self.client.post("/v1/speakers", json={"name": speaker}, headers=tenant)
            assert r.status_code in (201, 409), r.text
            key = self.client.post(f"/v1/speakers/{speaker}/keys", headers=tenant)
            assert key.status_code == 201, key.text
            self._senders[cached] = {"Authorization": f"Bearer {key.json()['key']}"}
        return self._senders[cached]

    def tenant(self, name: str) -> dict[str, str]:
        """Create a tenant and return the headers of a fresh key for it."""
        r = self.client.post("/v1/tenants", json={"name": name}, headers=self.admin)
        assert r.status_code in (201, 409), r.text
        key = self.client.post(f"/v1/tenants/{name}/keys", headers=self.admin)
        assert key.status_code == 201, key.text
        return {"Authorization": f"Bearer {key.json()['key']}"}


def settings_for(data_dir: Path, **overrides) -> ServiceSettings:
    options = {
        "data_dir": data_dir,
        "admin_key": ADMIN_KEY,
        "max_upload_bytes": 32 << 20,
        "max_unpacked_bytes": 64 << 20,
        "max_archive_members": 2000,
    }
    options.update(overrides)
    return ServiceSettings(**options)


class Api:
    """A real service's HTTP API over urllib (the service started by the ``start_service``
    fixture): each call gives the status and the JSON body, errors included."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.admin = {"Authorization": f"Bearer {ADMIN_KEY}"}

    def call(self, method: str, path: str, body: bytes | None = None, headers=None) -> tuple[int, dict]:
        request = urllib.request.Request(self.url + path, data=body, method=method, headers=headers or {})
        try:
            with urllib.request.urlopen(request, timeout=60) as r:
                return r.status, json.loads(r.read() or b"null")
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read() or b"null")

    def tenant(self, name: str) -> dict[str, str]:
        json_headers = {**self.admin, "Content-Type": "application/json"}
        self.call("POST", "/v1/tenants", json.dumps({"name": name}).encode(), json_headers)
        _, key = self.call("POST", f"/v1/tenants/{name}/keys", None, self.admin)
        return {"Authorization": f"Bearer {key['key']}"}

    def speaker(self, tenant: dict[str, str], name: str) -> None:
        body = json.dumps({"name": name}).encode()
        assert (
            self.call("POST", "/v1/speakers", body, {**tenant, "Content-Type": "application/json"})[0] == 201
        )

    def enrol(self, tenant: dict[str, str], speaker: str, archive: bytes) -> tuple[int, dict]:
        headers = {**tenant, "Content-Type": "application/zip"}
        return self.call("POST", f"/v1/speakers/{speaker}/enrolments", archive, headers)
