"""The one build-result type the build worker writes and the runner reads, and the one mapping of
the service's domain errors to HTTP answers."""

import json

import pytest

from service import enrolment
from service.build_result import BuildResult
from service.jobs import QueueFullError
from service.records import ConflictError, NotFoundError
from service.routes.common import DOMAIN_ERRORS, http_error


def test_a_result_round_trips_through_its_json() -> None:
    built = BuildResult(
        succeeded=True, version_id="ab" * 32, report={"geometry": {"rms": 0.01}}, peak_rss_mb=250.5
    )
    refused = BuildResult.failure("quality", "quality check failed: labels", report={"checks": []})
    for result in (built, refused):
        again = BuildResult.from_json(json.loads(json.dumps(result.to_json())))
        assert again == result
    assert built.to_json()["state"] == "succeeded" and refused.refused_by_the_gate
    assert not BuildResult.failure("limit", "time limit").refused_by_the_gate


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ([], "not a JSON object"),
        ({"state": "done"}, "state 'done'"),
        ({"state": "succeeded", "report": {}}, "a success needs its version_id"),
        ({"state": "failed", "kind": "boredom", "error": "x"}, "a failure needs a kind"),
        ({"state": "failed", "kind": "memory", "error": 3}, "error is not a string"),
        ({"state": "failed", "kind": "memory", "error": "x", "report": []}, "report is not an object"),
    ],
)
def test_a_malformed_result_is_refused(data, message) -> None:
    with pytest.raises(ValueError, match=message):
        BuildResult.from_json(data)


@pytest.mark.parametrize(
    ("error", "code"),
    [
        (NotFoundError("no speaker 'x'"), 404),
        (ConflictError("exists"), 409),
        (enrolment.UploadTooLargeError("big"), 413),
        (enrolment.QuotaExceededError("quota"), 413),
        (enrolment.MalformedLengthError("nan"), 400),
        (enrolment.UploadEmptyError("empty"), 422),
        (enrolment.CorpusRejectedError("manifest.json: missing"), 422),
        (enrolment.CorpusGoneError("gone"), 410),
        (QueueFullError("full"), 503),
    ],
)
def test_every_domain_error_has_its_answer(error: Exception, code: int) -> None:
    assert isinstance(error, DOMAIN_ERRORS)
    answer = http_error(error)
    assert answer.status_code == code and answer.detail == str(error.args[0])
    assert (answer.headers or {}).get("Retry-After") == ("30" if code == 503 else None)


def test_an_unknown_error_is_not_an_answer() -> None:
    with pytest.raises(TypeError, match="not a domain error: KeyError"):
        http_error(KeyError("x"))


def test_an_answer_s_detail_is_bounded() -> None:
    answer = http_error(enrolment.CorpusRejectedError("corpus upload: " + "x" * 100_000))
    assert len(answer.detail) < 2100 and answer.detail.endswith("(98015 more characters)")
