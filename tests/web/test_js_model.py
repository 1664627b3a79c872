"""The JavaScript artifact reader (web/src/artifact.js) against the Python reference: the same
version id, the contract, and the steps and FAP predictor SPEC 9.4 derives for format 1 models."""

from __future__ import annotations

import io
import zipfile

import pytest

from proto.artifact import artifact_to_bytes
from proto.quantisation import derive_steps, fap_predictor
from proto.speaker import model_fap_mapping
from tests.helpers.face_model import synthetic_face_model


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    model = synthetic_face_model()
    path = tmp_path_factory.mktemp("js-model") / "model.zip"
    path.write_bytes(artifact_to_bytes(model))
    return model, path


def test_the_js_reader_finds_the_version_id_and_the_contract(model_file, run_probe) -> None:
    model, path = model_file
    out = run_probe("probe.mjs", str(path))
    assert out["versionId"] == model.version_id
    assert (out["nPoints"], out["nParams"]) == (model.n_points, model.n_params)
    assert out["steps"] == list(model.contract.steps)


def test_the_js_derivations_for_format_1_models_match_the_reference(model_file, run_probe) -> None:
    model, path = model_file
    out = run_probe("probe.mjs", str(path))
    assert out["derivedSteps"] == pytest.approx(list(derive_steps(X0=model.X0, M_X=model.M_X)), rel=1e-12)
    expected = fap_predictor(model_fap_mapping(model), model.contract.steps).to_json()
    assert out["derivedPredictor"] == expected


def test_a_tampered_artifact_is_refused_by_the_js_reader(model_file, run_probe, tmp_path) -> None:
    _, path = model_file
    source = zipfile.ZipFile(path)
    tampered = io.BytesIO()
    with zipfile.ZipFile(tampered, "w", compression=zipfile.ZIP_DEFLATED) as out:
        for info in source.infolist():
            data = source.read(info)
            if info.filename == "arrays/X0.npy":
                data = data[:-1] + bytes([data[-1] ^ 1])
            out.writestr(info, data)
    bad = tmp_path / "tampered.zip"
    bad.write_bytes(tampered.getvalue())
    with pytest.raises(AssertionError, match="content hash mismatch"):
        run_probe("probe.mjs", str(bad))
