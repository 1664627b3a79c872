from pathlib import Path

import numpy as np
import pytest

from proto.camera import rotation_matrix
from proto.fap import (
    FAP_BY_NUMBER,
    FAP_TABLE,
    TRACKED_FAPS,
    compute_fapu,
    fap_mapping,
    faps_from_parameters,
    parameters_from_faps,
    quantise_faps,
)
from proto.fap_file import FapFile, FapFileError, FapFrame, format_fap, parse_fap
from proto.geometry import shape_from_alpha
from tests.helpers.face_model import synthetic_face_model

FIXTURES = Path(__file__).parents[1] / "fixtures" / "fap"


def test_table_has_the_68_faps_with_their_units():
    assert [s.number for s in FAP_TABLE] == list(range(1, 69))
    jaw = FAP_BY_NUMBER[3]
    assert (jaw.name, jaw.fapu, jaw.unidirectional, jaw.qp, jaw.i_max) == ("open_jaw", "MNS", True, 4, 1080)
    assert FAP_BY_NUMBER[48].fapu == "AU" and FAP_BY_NUMBER[48].qp == 170
    assert FAP_BY_NUMBER[53].fapu == "MW" and FAP_BY_NUMBER[53].direction == "left"
    assert TRACKED_FAPS == (*range(3, 19), 48, 49, 50, *range(51, 61))


@pytest.fixture(scope="module")
def demo_mapping():
    model = synthetic_face_model()
    neutral = np.asarray(model.contract.neutral_alpha)
    mapping = fap_mapping(
        X0=model.X0,
        M_X=model.M_X,
        feature_points=model.feature_points,
        neutral_alpha=neutral,
        given_fapu_cm=model.fapu_cm,
    )
    return model, mapping


def test_fapu_of_the_demo_face(demo_mapping):
    model, mapping = demo_mapping
    fapu = mapping.fapu_cm
    assert 4.5 < fapu["MW0"] < 5.5  # outer lip corners about 5 cm apart
    assert 0.8 < fapu["MNS0"] < 2.0  # nose-lip junction to the upper inner lip
    assert fapu["ES0"] == pytest.approx(6.4)  # given by the corpus: the mesh has no eyes
    with pytest.raises(ValueError, match="FAPU ENS0 .*ES0 .*IRISD0 .*cannot be computed") as error:
        compute_fapu(np.asarray(model.X0), feature_points=model.feature_points, given_cm={})
    assert "fapu_cm.ES0" in str(error.value) and "3.5 and 3.6" in str(error.value)
    assert "MW0" not in str(error.value)  # the lip corners are there


def test_fap_matrix_matches_the_displacement_formula(demo_mapping):
    model, mapping = demo_mapping
    fp = model.feature_points
    rng = np.random.default_rng(0)
    flip = np.array([1.0, -1.0, -1.0])  # facecodec head axes -> MPEG axes
    neutral = shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=mapping.neutral_alpha) * flip
    table = {
        3: ("2.1", 1, -1, "MNS0"),
        5: ("2.3", 1, +1, "MNS0"),
        6: ("2.4", 0, +1, "MW0"),
        14: ("2.1", 2, +1, "MNS0"),
        15: ("2.1", 0, -1, "MW0"),
        17: ("2.2", 2, +1, "MNS0"),
        18: ("2.10", 1, +1, "MNS0"),
        54: ("8.4", 0, -1, "MW0"),
        59: ("8.3", 1, +1, "MNS0"),
    }
    for _ in range(5):
        alpha = rng.normal(size=model.n_params)
        shape = shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=alpha) * flip
        faps = faps_from_parameters(mapping, alpha=alpha, rotation=np.zeros(3))
        for number, (label, axis, sign, unit) in table.items():
            expected = (
                sign * (shape[fp[label], axis] - neutral[fp[label], axis]) * 1024 / mapping.fapu_cm[unit]
            )
            assert faps[number] == pytest.approx(expected, rel=1e-9, abs=1e-9)
    at_neutral = faps_from_parameters(mapping, alpha=mapping.neutral_alpha, rotation=np.zeros(3))
    assert all(abs(v) < 1e-9 for v in at_neutral.values())


def test_opening_the_jaw_gives_positive_open_jaw_and_a_lowered_lower_lip(demo_mapping):
    model, mapping = demo_mapping
    alpha = np.array(mapping.neutral_alpha)
    alpha[0] += 2.0  # jaw1 positive opens the jaw
    faps = faps_from_parameters(mapping, alpha=alpha, rotation=np.zeros(3))
    assert faps[3] > 100  # open_jaw
    assert faps[5] < -100  # raise_b_midlip: the lower lip goes down with the jaw (absolute)


def test_head_rotation_faps_follow_the_standard_directions():
    from proto.fap import FapMapping

    empty = FapMapping(numbers=(), matrix=np.zeros((0, 1)), neutral_alpha=np.zeros(1), fapu_cm={})
    # A nod down in the head frame (y down, z into the head): rotate about +x.
    nod = faps_from_parameters(empty, alpha=[0.0], rotation=[0.1, 0.0, 0.0])
    assert nod[48] == pytest.approx(0.1e5) and abs(nod[49]) < 1e-6 and abs(nod[50]) < 1e-6
    down = rotation_matrix([0.1, 0.0, 0.0]) @ np.array([0.0, 0.0, -1.0])  # the face's forward vector
    assert down[1] > 0  # points down (y is down)
    turn_left = faps_from_parameters(empty, alpha=[0.0], rotation=[0.0, -0.2, 0.0])
    assert turn_left[49] == pytest.approx(0.2e5)
    left = rotation_matrix([0.0, -0.2, 0.0]) @ np.array([0.0, 0.0, -1.0])
    assert left[0] > 0  # towards the speaker's left (+x)


def test_reverse_path_recovers_parameters_and_rotation(demo_mapping):
    model, mapping = demo_mapping
    rng = np.random.default_rng(1)
    for _ in range(5):
        alpha = rng.normal(size=model.n_params)
        rotation = rng.normal(0, 0.1, 3)
        faps = faps_from_parameters(mapping, alpha=alpha, rotation=rotation)
        back_alpha, back_rotation = parameters_from_faps(mapping, faps)
        np.testing.assert_allclose(back_alpha, alpha, atol=1e-8)
        np.testing.assert_allclose(back_rotation, rotation, atol=1e-9)
    head_only, _ = parameters_from_faps(mapping, {48: 100.0})
    np.testing.assert_allclose(head_only, mapping.neutral_alpha)  # no jaw or lip FAP: neutral


def test_quantise_faps_clamps_unidirectional_and_range():
    q = quantise_faps({3: -50.4, 4: 12.6, 48: 10_000_000.0})
    assert q == {3: 0, 4: 13, 48: 1860 * 170}


@pytest.mark.parametrize(
    ("name", "version", "fps", "declared", "n_frames"),
    [("xface_anger.fap", "2.1", 25.0, 108, 108), ("vreng_jag.fap", "2.0", 5.0, 169, 169)],
)
def test_reads_the_real_sample_files(shared_dir, name, version, fps, declared, n_frames):
    fap = parse_fap((shared_dir / "fap-samples" / name).read_bytes().decode("latin-1"))
    assert (fap.version, fap.fps, fap.n_frames_declared, len(fap.frames)) == (
        version,
        fps,
        declared,
        n_frames,
    )
    assert fap.frames[0].number == 0
    if name == "xface_anger.fap":
        assert fap.name == "C:\\Users\\balci\\Work\\FACE\\exml2fap\\files\\TempFile"
        assert len(fap.frames[24].values) == 48 and fap.frames[24].values[3] == 314
    else:
        assert sorted(fap.frames[0].values) == list(range(3, 69))
        assert fap.frames[0].values[3] == 57 and fap.frames[0].values[48] == -7716
        assert all(abs(f.values[5] + 2 * f.values[3]) <= 1 for f in fap.frames)


def test_own_fixtures_exercise_every_quirk():
    xface = parse_fap((FIXTURES / "xface_style.fap").read_bytes().decode())
    assert xface.name == "C:\\Capture Files\\session one\\take 3"  # spaces, digits, a Windows path
    assert (xface.fps, xface.n_frames_declared) == (25.0, 3)  # fps = second to last, frames = last
    assert xface.frames[0].viseme == (1, 6, 63, 0)  # FAP 1 with 4 tokens
    assert xface.frames[2].expression == (3, 63, 1, 10, 1, 0)  # FAP 2 with 6 tokens
    assert dict(xface.frames[1].values) == {3: 200, 4: -80, 5: -100, 48: 1200}
    greta = parse_fap((FIXTURES / "greta_style.fap").read_bytes().decode())
    assert greta.version == "2.2" and greta.name == "greta lips"
    assert greta.frames[0].viseme == (10,)  # FAP 1 as one token, 69-token mask, tabs
    assert dict(greta.frames[1].values) == {3: 250, 5: -300, 51: -15, 52: -300}
    vreng = parse_fap((FIXTURES / "vreng_style.fap").read_bytes().decode())
    assert vreng.version == "2.0" and len(vreng.frames) == 3 and vreng.n_frames_declared == 4
    assert len(vreng.frames[2].values) == 66


def test_writer_output_reads_back_and_follows_the_player_conventions():
    frames = tuple(FapFrame(number=i, values={3: 10 * i, 5: -20 * i, 48: 300, 51: i}) for i in range(3))
    text = format_fap(FapFile(version="2.1", name="demo a", fps=25.0, n_frames_declared=3, frames=frames))
    lines = text.split("\n")
    assert lines[0] == "2.1 demo_a 25 3"
    assert "\r" not in text and "  " not in text and text.endswith("\n")
    assert len(lines[1].split()) == 68 and lines[1].split()[:2] == ["0", "0"]
    assert lines[2] == "0 0 0 300 0"
    back = parse_fap(text)
    assert [dict(f.values) for f in back.frames] == [dict(f.values) for f in frames]


def test_real_sample_round_trips_through_the_writer(shared_dir):
    fap = parse_fap((shared_dir / "fap-samples" / "vreng_jag.fap").read_bytes().decode("latin-1"))
    again = parse_fap(format_fap(fap))
    assert [dict(f.values) for f in again.frames] == [dict(f.values) for f in fap.frames]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "line 1: no header"),
        ("# only a comment\n", "line 1: no header"),
        ("2.1 25\n", "line 1: header needs"),
        ("3.1 body.bap 25 1\n", "line 1: unsupported version 3.1"),
        ("2.1 x fast 1\n", "line 1: frame rate 'fast' is not a number"),
        ("2.1 x 25 1\n0 1 0\n0 1\n", "line 2: mask needs 68 tokens of 0 or 1, got 3 tokens"),
        (
            "2.1 x 25 1\n" + " ".join(["0", "0", "1"] + ["0"] * 65) + "\n0 1 2\n",
            "line 3: expected 1 values for the masked FAPs, got 2",
        ),
        (
            "2.1 x 25 1\n" + " ".join(["0", "0", "1"] + ["0"] * 65) + "\n0 abc\n",
            "line 3: FAP 3 value 'abc' is not a number",
        ),
        ("2.1 x 25 1\n" + " ".join(["1"] + ["0"] * 67) + "\n0 1 2\n", r"line 3: expected 4 \(or 1\) values"),
        ("2.1 x 25 1\n" + " ".join(["2"] * 68) + "\n0\n", "line 2: mask needs"),
        # Numbers are ASCII digits, as every writer writes them (Python's float takes these).
        ("2.1 x \u0663.\u0663 1\n", "line 1: frame rate '\u0663.\u0663' is not a number"),
        ("2.1 x infinity 1\n", "line 1: frame rate 'infinity' is not a number"),
        ("2.1 x 25 1_0\n", "line 1: frame count '1_0' is not a number"),
        (
            "2.1 x 25 1\n" + " ".join(["0", "0", "1"] + ["0"] * 65) + "\n0 \u0663\n",
            "line 3: FAP 3 value '\u0663' is not a number",
        ),
    ],
)
def test_malformed_files_name_the_line_and_reason(text, message):
    with pytest.raises(FapFileError, match=message):
        parse_fap(text)
