import io
import json
import zipfile

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from proto.artifact import (
    FORMAT_VERSION,
    ArtifactError,
    artifact_from_bytes,
    artifact_to_bytes,
)
from proto.contract import SpeakerContract
from tests.helpers.factories import random_speaker_model


def rewrite(data: bytes, *, manifest=None, replace: dict[str, bytes] | None = None, drop=()) -> bytes:
    """Re-zip an artifact with an edited manifest and/or members."""
    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            if info.filename in drop:
                continue
            body = src.read(info.filename)
            if info.filename == "manifest.json" and manifest is not None:
                body = json.dumps(manifest(json.loads(body))).encode()
            if replace and info.filename in replace:
                body = replace[info.filename]
            dst.writestr(info.filename, body)
    return out.getvalue()


def test_round_trip_is_exact_and_deterministic():
    model = random_speaker_model(3)
    data = artifact_to_bytes(model)
    back = artifact_from_bytes(data)
    assert back.version_id == model.version_id
    assert artifact_to_bytes(back) == data
    np.testing.assert_array_equal(back.M_X, model.M_X)
    assert back.point_groups == model.point_groups
    assert back.feature_points == model.feature_points
    assert back.appearance["la_lin"].params["sigma0"] == 2.5
    np.testing.assert_array_equal(
        back.appearance["la_lin"].arrays["M_D"], model.appearance["la_lin"].arrays["M_D"]
    )
    assert back.metadata == model.metadata
    assert back.intrinsics == model.intrinsics


def test_same_content_same_version_id_and_any_change_changes_it():
    a, b = random_speaker_model(5), random_speaker_model(5)
    assert a.version_id == b.version_id
    assert len(a.version_id) == 64
    m_x = np.array(a.M_X)
    m_x[0, 0, 0] += 1e-12
    changed = type(a)(**{f: getattr(a, f) for f in a.__dataclass_fields__} | {"M_X": m_x})
    assert changed.version_id != a.version_id


def test_arrays_are_read_only():
    model = random_speaker_model(1)
    with pytest.raises(ValueError):
        model.X0[0, 0] = 1.0
    with pytest.raises(ValueError):
        model.appearance["la_lin"].arrays["d0"][0, 0] = 1.0
    with pytest.raises(TypeError):
        model.point_groups["new"] = (1,)  # type: ignore[index]


def test_unknown_future_version_is_refused():
    data = rewrite(
        artifact_to_bytes(random_speaker_model()),
        manifest=lambda m: m | {"format_version": FORMAT_VERSION + 1},
    )
    with pytest.raises(ArtifactError, match=r"unsupported format_version 3 \(this build reads \[1, 2\]\)"):
        artifact_from_bytes(data)


def test_wrong_format_name_and_not_a_zip():
    with pytest.raises(ArtifactError, match="not a zip file"):
        artifact_from_bytes(b"\x80\x04K\x01.")  # a pickle is just bytes that are not a zip
    data = rewrite(artifact_to_bytes(random_speaker_model()), manifest=lambda m: m | {"format": "other"})
    with pytest.raises(ArtifactError, match="format is 'other'"):
        artifact_from_bytes(data)


def test_tampered_array_fails_the_content_hash():
    model = random_speaker_model()
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asarray(model.X0) + 1.0, allow_pickle=False)
    data = rewrite(artifact_to_bytes(model), replace={"arrays/X0.npy": buf.getvalue()})
    with pytest.raises(ArtifactError, match="content hash mismatch"):
        artifact_from_bytes(data)


def test_object_arrays_are_never_unpickled():
    model = random_speaker_model()
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    data = rewrite(artifact_to_bytes(model), replace={"arrays/X0.npy": buf.getvalue()})
    with pytest.raises(ArtifactError, match="not a valid .npy"):
        artifact_from_bytes(data)


def test_missing_member_and_bad_manifest():
    data = artifact_to_bytes(random_speaker_model())
    with pytest.raises(ArtifactError, match="missing member arrays/M_X.npy"):
        artifact_from_bytes(rewrite(data, drop=("arrays/M_X.npy",)))
    with pytest.raises(ArtifactError, match="manifest.json is not valid JSON"):
        artifact_from_bytes(rewrite(data, replace={"manifest.json": b"{not json"}))
    with pytest.raises(ArtifactError, match="missing member manifest.json"):
        artifact_from_bytes(rewrite(data, drop=("manifest.json",)))


def test_oversized_input_is_refused_before_parsing():
    with pytest.raises(ArtifactError, match="exceeds the limit"):
        artifact_from_bytes(b"0" * 101, max_bytes=100)


def test_shape_validation_in_constructor():
    model = random_speaker_model()
    fields = {f: getattr(model, f) for f in model.__dataclass_fields__}
    with pytest.raises(ArtifactError, match=r"M_X: expected shape \(12, 3, 6\)"):
        type(model)(**fields | {"M_X": np.zeros((12, 3, 5))})
    with pytest.raises(ArtifactError, match="X0: contains NaN"):
        type(model)(**fields | {"X0": np.full((12, 3), np.nan)})
    with pytest.raises(ArtifactError, match="triangles: indices must be"):
        type(model)(**fields | {"triangles": np.array([[0, 1, 99]])})


@given(seed=st.integers(0, 2**16), n_points=st.integers(9, 40), n_params=st.integers(1, 8))
@settings(max_examples=25, deadline=None)
def test_round_trip_property(seed, n_points, n_params):
    model = random_speaker_model(seed, n_points=n_points, n_params=n_params, appearance=seed % 2 == 0)
    back = artifact_from_bytes(artifact_to_bytes(model))
    assert back.version_id == model.version_id
    np.testing.assert_array_equal(back.alpha_training, model.alpha_training)


@given(st.binary(max_size=2000))
@settings(max_examples=200, deadline=None)
def test_random_bytes_raise_only_artifact_error(data):
    with pytest.raises(ArtifactError):
        artifact_from_bytes(data)


@given(st.data())
@settings(max_examples=100, deadline=None)
def test_mutated_artifacts_raise_only_artifact_error(data):
    good = bytearray(artifact_to_bytes(random_speaker_model(appearance=False)))
    for _ in range(data.draw(st.integers(1, 8))):
        pos = data.draw(st.integers(0, len(good) - 1))
        good[pos] = data.draw(st.integers(0, 255))
    try:
        artifact_from_bytes(bytes(good))
    except ArtifactError:
        pass


def test_format_1_artifacts_load_with_their_contract_and_keep_their_id():
    """A model as builds before the typed contract made it: contract keys in the metadata."""
    from dataclasses import replace

    base = random_speaker_model()
    k = base.n_params
    legacy = {
        **base.metadata,
        "neutral_alpha": [0.5] * k,
        "neutral_pose": [0.1, -2.0, 30.0, 0.0, 0.01, 0.0],
        "wire": {"steps": [0.01] * (k + 6)},
    }
    v1 = replace(
        base,
        metadata=legacy,
        contract=SpeakerContract.from_metadata(legacy, X0=base.X0, M_X=base.M_X),
        format_version=1,
    )
    data = artifact_to_bytes(v1)
    manifest = json.loads(zipfile.ZipFile(io.BytesIO(data)).read("manifest.json"))
    assert manifest["format_version"] == 1 and "contract" not in manifest
    loaded = artifact_from_bytes(data)
    assert loaded.format_version == 1 and loaded.version_id == v1.version_id == manifest["model_version"]
    assert artifact_to_bytes(loaded) == data  # same bytes, same id
    assert loaded.contract.steps == (0.01,) * (k + 6) and loaded.contract.neutral_pose[2] == 30.0
    assert loaded.contract.pose_std is None and loaded.contract.fap_predictor is None
    # Converted to format 2: the contract moves out of the metadata, the id changes.
    v2 = replace(loaded, format_version=2)
    assert "wire" not in v2.metadata and v2.version_id != v1.version_id
    again = artifact_from_bytes(artifact_to_bytes(v2))
    assert again.format_version == 2 and again.contract.to_json() == v2.contract.to_json()
    # A stale metadata key next to a contract that says otherwise is refused.
    with pytest.raises(
        ArtifactError, match=r"metadata keys \['neutral_pose'\] say otherwise than the contract"
    ):
        replace(v2, metadata={**v2.metadata, "neutral_pose": [0.0, 0.0, 20.0, 0.0, 0.0, 0.0]})


def rehashed(manifest: dict, data: bytes) -> dict:
    """``manifest`` with the content hash of its own fields and ``data``'s arrays."""
    from proto.artifact import _content_hash
    from proto.npy import parse_npy

    archive = zipfile.ZipFile(io.BytesIO(data))
    arrays = {name: parse_npy(archive.read(f"arrays/{name}.npy")) for name in manifest["arrays"]}
    return manifest | {"model_version": _content_hash(manifest, arrays)}


def test_format_2_needs_a_well_formed_contract():
    data = artifact_to_bytes(random_speaker_model())
    with pytest.raises(ArtifactError, match="format 2 needs a 'contract'"):
        artifact_from_bytes(
            rewrite(data, manifest=lambda m: rehashed({k: v for k, v in m.items() if k != "contract"}, data))
        )
    with pytest.raises(ArtifactError, match="contract: missing field 'steps'"):
        artifact_from_bytes(
            rewrite(
                data,
                manifest=lambda m: rehashed(
                    m | {"contract": {k: v for k, v in m["contract"].items() if k != "steps"}}, data
                ),
            )
        )


def test_a_format_1_model_without_any_contract_key_gets_the_defaults():
    """The oldest builds stored neither a neutral posture nor steps: decoders derive them (the
    meeting used to raise KeyError out of its loop for such a model)."""
    from dataclasses import replace

    from proto.contract import DEFAULT_NEUTRAL_POSE
    from proto.quantisation import derive_steps
    from proto.speaker import quantisation_steps

    base = random_speaker_model()
    old = {"builder": "old"}
    bare = replace(
        base,
        metadata=old,
        contract=SpeakerContract.from_metadata(old, X0=base.X0, M_X=base.M_X),
        format_version=1,
    )
    loaded = artifact_from_bytes(artifact_to_bytes(bare))
    assert quantisation_steps(loaded) == derive_steps(X0=loaded.X0, M_X=loaded.M_X)
    assert loaded.contract.neutral_alpha.tolist() == [0.0] * loaded.n_params
    assert tuple(loaded.contract.neutral_pose) == DEFAULT_NEUTRAL_POSE
    with pytest.raises(ValueError, match="read-only"):
        loaded.contract.neutral_alpha[0] = 1.0
