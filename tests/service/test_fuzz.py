"""Schema-driven fuzzing over the service's own OpenAPI document.

For every operation the spec lists, Hypothesis draws path parameters (valid by the spec's
pattern, or arbitrary text), query strings, a body (shaped by the request schema with wrong types
and extra fields mixed in, arbitrary JSON, or arbitrary bytes under any content type) and a
credential (admin, tenant, revoked, garbage, none). Every answer must be a documented kind of
client error or success, never a 5xx; the in-process client re-raises any exception the app
does not handle, and the server log is checked for tracebacks.
"""

from __future__ import annotations

import json
import logging
import string
from urllib.parse import quote

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

pytestmark = pytest.mark.slow

JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=12,
)
TEXT = st.text(alphabet=string.printable + "é/%.", max_size=70)


def _resolve(spec, schema):
    while "$ref" in schema:
        name = schema["$ref"].rsplit("/", 1)[-1]
        schema = spec["components"]["schemas"][name]
    return schema


def _value_for(spec, schema):
    schema = _resolve(spec, schema or {})
    if "anyOf" in schema:
        return st.one_of([_value_for(spec, s) for s in schema["anyOf"]])
    kind = schema.get("type")
    if kind == "string":
        if "pattern" in schema:
            # Names that exist in the fuzzed service, any valid value, or anything at all.
            known = st.sampled_from(["acme", "alice", "current", "0" * 64])
            return known | st.from_regex(schema["pattern"], fullmatch=True) | TEXT
        return TEXT
    if kind == "object":
        props = schema.get("properties", {})
        return st.fixed_dictionaries(
            {k: _value_for(spec, v) for k, v in props.items()},
            optional={"unexpected": JSON},
        )
    return JSON


@pytest.fixture(scope="module")
def fuzz_target(tmp_path_factory):

    from service.api import create_app
    from tests.helpers.service import ADMIN_KEY, CheckedClient, settings_for

    data_dir = tmp_path_factory.mktemp("fuzz") / "service"
    with CheckedClient(create_app(settings_for(data_dir)), raise_server_exceptions=True) as client:
        client.strict = False  # recorded, checked by test_every_fuzzed_response_is_declared
        admin = {"Authorization": f"Bearer {ADMIN_KEY}"}
        client.post("/v1/tenants", json={"name": "acme"}, headers=admin)
        key = client.post("/v1/tenants/acme/keys", headers=admin).json()
        revoked = client.post("/v1/tenants/acme/keys", headers=admin).json()
        client.delete(f"/v1/tenants/acme/keys/{revoked['id']}", headers=admin)
        tenant = {"Authorization": f"Bearer {key['key']}"}
        client.post("/v1/speakers", json={"name": "alice"}, headers=tenant)
        credentials = [
            admin,
            tenant,
            admin,
            tenant,
            tenant,
            {"Authorization": f"Bearer {revoked['key']}"},
            {"Authorization": "Bearer garbage"},
            {"Authorization": "Basic Zm9vOmJhcg=="},
            {},
        ]
        spec = client.get("/openapi.json").json()
        operations = [
            (method.upper(), path, op)
            for path, item in spec["paths"].items()
            for method, op in item.items()
            if method in ("get", "post", "put", "delete", "patch")
        ]
        yield client, spec, operations, credentials


def test_openapi_lists_every_route(fuzz_target):
    _, spec, operations, _ = fuzz_target
    paths = {p for _, p, _ in operations}
    assert {
        "/v1/speakers",
        "/v1/speakers/{speaker}/enrolments",
        "/v1/jobs/{job_id}/events",
        "/metrics",
    } <= paths


@settings(
    max_examples=600,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=st.data())
def test_no_request_produces_a_server_error(fuzz_target, caplog, data):
    client, spec, operations, credentials = fuzz_target
    method, path, op = data.draw(st.sampled_from(operations), label="operation")
    url = path
    for param in op.get("parameters", []):
        if param["in"] != "path":
            continue
        value = data.draw(_value_for(spec, param.get("schema")), label=param["name"])
        if not isinstance(value, str) or not value:
            value = "x"
        url = url.replace("{" + param["name"] + "}", quote(value, safe=""))
    query = data.draw(
        st.dictionaries(st.sampled_from(["version", "limit", "x"]), TEXT, max_size=2), label="query"
    )
    headers = dict(data.draw(st.sampled_from(credentials), label="credential"))
    body = op.get("requestBody", {}).get("content", {})
    kwargs: dict = {}
    choice = data.draw(st.sampled_from(["schema", "json", "bytes", "none"]), label="body kind")
    value = None
    if choice == "schema" and "application/json" in body:
        value = data.draw(_value_for(spec, body["application/json"]["schema"]), label="body")
    elif choice in ("schema", "json"):
        value = data.draw(JSON, label="json")
    if choice in ("schema", "json"):
        # Serialised here so that NaN and Infinity reach the server, as a hostile client sends them.
        kwargs["content"] = json.dumps(value).encode()
        headers["Content-Type"] = "application/json"
    elif choice == "bytes":
        kwargs["content"] = data.draw(st.binary(max_size=300), label="bytes")
        headers["Content-Type"] = data.draw(
            st.sampled_from(["application/zip", "application/x-tar", "application/json", "text/plain", ""]),
            label="content type",
        )
    with caplog.at_level(logging.ERROR):
        response = client.request(method, url, params=query, headers=headers, **kwargs)
    event(f"{method} {path} -> {response.status_code}")
    assert response.status_code < 500, (method, url, response.status_code, response.text)
    assert not [r for r in caplog.records if r.exc_info], [r.getMessage() for r in caplog.records]


def test_every_fuzzed_response_is_declared_in_the_openapi_document(fuzz_target):
    """After the fuzzing above: every response it saw had a declared status and body schema."""
    client = fuzz_target[0]
    assert client.checked > 100
    assert client.problems == [], sorted(set(client.problems))[:20]
