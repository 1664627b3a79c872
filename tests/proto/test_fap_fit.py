"""The regularised fit of FAPs to parameters (docs/fap.md): any subset of FAPs gives a plausible
face, the encoder's own FAPs play back as the tracked shape."""

import re
from pathlib import Path

import numpy as np
import pytest

from encoder.metrics import articulatory_measures, projected_triangle_areas, rms_3d_error
from proto.fap import FAP_BY_NUMBER, ROTATION_FAPS, faps_from_parameters, parameters_from_faps, quantise_faps
from proto.fap_file import parse_fap
from proto.geometry import delegate_shape
from proto.speaker import model_fap_mapping, neutral_posture
from tests.helpers.face_model import synthetic_face_model

DOC = Path(__file__).parents[2] / "docs" / "fap.md"
HEAD_MEASURES = {"head_pitch": 0, "head_yaw": 1, "head_roll": 2}


def doc_table() -> list[tuple[int, str, int]]:
    rows = re.findall(r"^\| (\d+) \| \w+ \| (\w+) \| ([+-]) \|$", DOC.read_text(), flags=re.MULTILINE)
    return [(int(n), measure, 1 if sign == "+" else -1) for n, measure, sign in rows]


@pytest.fixture(scope="module")
def speaker():
    model = synthetic_face_model()
    return model, model_fap_mapping(model)


def shape(model, alpha):
    """The shape a FAP player shows: the linear shape with the lip-contact rule (SPEC 2.2)."""
    return delegate_shape(model, alpha)


def measures(model, alpha):
    return articulatory_measures(shape(model, alpha), feature_points=model.feature_points)


def test_the_docs_table_names_every_fap_the_encoder_writes_but_shift_jaw(speaker):
    _, mapping = speaker
    numbers = {n for n, _, _ in doc_table()}
    assert numbers == (set(mapping.numbers) | set(ROTATION_FAPS)) - {15}


@pytest.mark.parametrize(("number", "measure", "direction"), doc_table())
def test_each_fap_alone_moves_its_measure_monotonically(speaker, number, measure, direction):
    model, mapping = speaker
    if measure in HEAD_MEASURES:
        for value in (-20000.0, -5000.0, 5000.0, 20000.0):
            alpha, rotation = parameters_from_faps(mapping, {number: value})
            np.testing.assert_allclose(alpha, mapping.neutral_alpha)
            back = faps_from_parameters(mapping, alpha=alpha, rotation=rotation)
            assert back[number] == pytest.approx(value, abs=1e-6)
            assert all(abs(back[n]) < 1e-6 for n in ROTATION_FAPS if n != number)
        return
    row = mapping.numbers.index(number)
    prior = mapping.prior
    values = np.linspace(prior.fap_low[row], prior.fap_high[row], 25)
    if FAP_BY_NUMBER[number].unidirectional:
        values = values[values >= 0]
    seen = np.array([measures(model, parameters_from_faps(mapping, {number: v})[0])[measure] for v in values])
    steps = direction * np.diff(seen)
    assert np.all(steps >= -1e-6), f"FAP {number} moves {measure} both ways: {np.round(seen, 3)}"
    assert direction * (seen[-1] - seen[0]) > 0.05  # cm: it visibly moves


def test_corner_stretch_widens_the_mouth_rather_than_opening_it(speaker):
    model, mapping = speaker
    neutral = measures(model, mapping.neutral_alpha)
    row = mapping.numbers.index(6)
    value = mapping.prior.fap_high[row]
    stretched = measures(model, parameters_from_faps(mapping, {6: value, 7: value, 53: value, 54: value})[0])
    widening = stretched["lip_width"] - neutral["lip_width"]
    assert widening > 0.2
    assert abs(stretched["lip_aperture"] - neutral["lip_aperture"]) < widening / 2
    assert abs(stretched["jaw_opening"] - neutral["jaw_opening"]) < widening / 2


def test_head_only_faps_turn_the_neutral_face(speaker):
    _, mapping = speaker
    alpha, rotation = parameters_from_faps(mapping, {48: 10000, 49: -5000, 50: 2000})
    np.testing.assert_allclose(alpha, mapping.neutral_alpha)
    assert np.linalg.norm(rotation) == pytest.approx(np.linalg.norm([0.1, 0.05, 0.02]), rel=0.05)
    alpha, rotation = parameters_from_faps(mapping, {})
    np.testing.assert_allclose(alpha, mapping.neutral_alpha)
    np.testing.assert_allclose(rotation, 0.0)


def test_any_subset_with_wild_values_stays_in_the_training_range(speaker):
    _, mapping = speaker
    rng = np.random.default_rng(3)
    for _ in range(40):
        chosen = rng.choice(mapping.numbers, size=rng.integers(1, 6), replace=False)
        faps = {int(n): float(rng.uniform(-3000, 3000)) for n in chosen}
        alpha, _ = parameters_from_faps(mapping, faps)
        assert np.all(alpha >= mapping.prior.low - 1e-9) and np.all(alpha <= mapping.prior.high + 1e-9)


def test_the_encoders_faps_play_back_as_the_encoded_shape(speaker):
    """Training postures and mixtures of them, with head rotations: FAPs written as a file
    writes them (rounded, unidirectional ones clamped at 0), fitted back."""
    model, mapping = speaker
    rng = np.random.default_rng(4)
    training = np.asarray(model.alpha_training)
    errors, clamped = [], 0
    for _ in range(60):
        w = rng.dirichlet(np.full(3, 0.5))
        alpha = w @ training[rng.choice(len(training), size=3, replace=False)]
        rotation = rng.normal(0, 0.08, 3)
        faps = faps_from_parameters(mapping, alpha=alpha, rotation=rotation)
        clamped += any(faps[n] < 0 for n in faps if FAP_BY_NUMBER[n].unidirectional)
        back_alpha, back_rotation = parameters_from_faps(mapping, quantise_faps(faps))
        errors.append(float(rms_3d_error(shape(model, back_alpha), shape(model, alpha))))
        np.testing.assert_allclose(back_rotation, rotation, atol=2e-5)
    assert clamped > 5  # the case the issue found: a jaw behind the standard's neutral
    assert max(errors) < 0.02, max(errors)


@pytest.mark.parametrize("name", ["xface_anger.fap", "vreng_jag.fap"])
def test_real_files_play_without_folding_the_face(speaker, shared_dir, name):
    """No triangle the neutral face shows (at a quarter of its frontal area or more) flips its
    projected orientation, except where an enrolment posture at the same head rotation flips it
    too (the model's own folds)."""
    model, mapping = speaker
    _, pose = neutral_posture(model)
    training = np.asarray(model.alpha_training)

    def areas(alpha, rotation):
        return projected_triangle_areas(
            shape(model, alpha),
            triangles=model.triangles,
            intrinsics=model.intrinsics,
            translation=pose[:3],
            rotation=rotation,
        )

    frontal = areas(mapping.neutral_alpha, pose[3:])
    fap = parse_fap((shared_dir / "fap-samples" / name).read_text(encoding="latin-1"))
    folds = 0
    for frame in fap.frames:
        alpha, rotation = parameters_from_faps(mapping, frame.values)
        assert np.all(alpha >= mapping.prior.low - 1e-9) and np.all(alpha <= mapping.prior.high + 1e-9)
        neutral = areas(mapping.neutral_alpha, rotation)
        own = np.zeros(len(neutral), dtype=bool)
        for posture in training:
            own |= np.sign(areas(posture, rotation)) != np.sign(neutral)
        facing = np.abs(neutral) >= 0.25 * np.abs(frontal)
        folds += int(np.sum((np.sign(areas(alpha, rotation)) != np.sign(neutral)) & facing & ~own))
    assert folds == 0
