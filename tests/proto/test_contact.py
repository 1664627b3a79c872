"""The lip-contact rule (proto/contact.py, proto/SPEC.md 2.2): pairs, gaps, and the FAPs that follow it."""

import numpy as np
import pytest

from encoder.metrics import lip_measures
from proto.contact import LIP_CONTACT_GAP_CM, LipContact, contact_gap, lip_contact, lip_contact_pairs
from proto.fap import fap_mapping, faps_from_parameters
from proto.geometry import delegate_shape, shape_from_alpha
from tests.helpers.face_model import synthetic_face_model

TAU = LIP_CONTACT_GAP_CM


def test_the_contact_gap_closes_small_gaps_and_opens_continuously():
    g = np.array([-0.2, 0.0, 0.5 * TAU, TAU, 1.5 * TAU, 2 * TAU, 3 * TAU])
    np.testing.assert_allclose(contact_gap(g), [0, 0, 0, 0, TAU, 2 * TAU, 3 * TAU])
    # Continuous at both knots, monotonic everywhere.
    fine = np.linspace(-1, 1, 20001)
    out = contact_gap(fine)
    assert np.all(np.diff(out) >= 0) and np.max(np.abs(np.diff(out))) < 3 * (fine[1] - fine[0])


def _slit():
    """A mouth slit of three upper and three lower points (y down), two corners, one cheek point."""
    X0 = np.array(
        [
            [-1.0, 0.0, 0],  # 0 corner
            [-0.5, -0.05, 0],  # 1 upper
            [0.0, -0.05, 0],  # 2 upper
            [0.5, -0.05, 0],  # 3 upper
            [1.0, 0.0, 0],  # 4 corner
            [-0.45, 0.05, 0],  # 5 lower
            [0.05, 0.05, 0],  # 6 lower
            [0.55, 0.05, 0],  # 7 lower
            [0.0, 2.0, 0],  # 8 chin, not a lip point
        ]
    )
    groups = {
        "lip_inner": (0, 1, 2, 3, 4, 5, 6, 7),
        "lip_upper": (0, 1, 2, 3, 4),
        "lip_lower": (0, 4, 5, 6, 7),
    }
    return X0, groups


def test_pairs_match_each_upper_edge_point_with_the_nearest_lower_one_and_leave_the_corners():
    X0, groups = _slit()
    contact = lip_contact_pairs(X0=X0, point_groups=groups)
    assert contact.upper.tolist() == [1, 2, 3] and contact.lower.tolist() == [5, 6, 7]
    assert not contact.upper.flags.writeable
    # No lower edge (a model without the slit's groups): no pairs, the rule changes nothing.
    none = lip_contact_pairs(X0=X0, point_groups={"lip_inner": (1, 2), "lip_upper": (1, 2)})
    assert none.n_pairs == 0
    np.testing.assert_array_equal(lip_contact(X0, none), X0)


def test_lips_within_tau_touch_crossed_lips_meet_at_their_midline_and_nothing_else_moves():
    X0, groups = _slit()
    contact = lip_contact_pairs(X0=X0, point_groups=groups)
    shape = X0.copy()
    shape[[5, 6, 7], 1] = [-0.05 + 0.5 * TAU, -0.05 - 0.04, -0.05 + 5 * TAU]  # nearly shut, crossed, open
    out = lip_contact(shape, contact)
    assert out[5, 1] == pytest.approx(out[1, 1]) and out[6, 1] == pytest.approx(out[2, 1])
    assert (out[1, 1] + out[5, 1]) / 2 == pytest.approx((shape[1, 1] + shape[5, 1]) / 2)  # symmetric
    assert out[6, 1] == pytest.approx(-0.05 - 0.02)  # crossed by 0.04: both at the midline
    np.testing.assert_array_equal(out[[3, 7]], shape[[3, 7]])  # open: untouched
    np.testing.assert_array_equal(out[[0, 4, 8]], shape[[0, 4, 8]])  # corners and the rest
    np.testing.assert_array_equal(out[:, [0, 2]], shape[:, [0, 2]])  # only y moves
    frames = lip_contact(np.stack([shape, X0]), contact)  # a batch of frames
    np.testing.assert_array_equal(frames[0], out)
    with pytest.raises(ValueError, match="lower"):
        LipContact(upper=np.array([1, 2]), lower=np.array([5]))


@pytest.fixture(scope="module")
def demo_model():
    model = synthetic_face_model()
    return model


def _alphas_near_closure(model, contact):
    """Parameters along each mode from the neutral face whose slit gaps fall below 2 tau."""
    neutral = np.asarray(model.contract.neutral_alpha)
    found = []
    for j in range(model.n_params):
        for t in np.linspace(-3, 3, 61):
            alpha = neutral.copy()
            alpha[j] += t
            shape = shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=alpha)
            g = shape[contact.lower, 1] - shape[contact.upper, 1]
            if np.any(g < 2 * TAU):
                found.append(alpha)
    return found


def test_the_delegate_closes_the_demo_speakers_lips(demo_model):
    model = demo_model
    contact = lip_contact_pairs(X0=model.X0, point_groups=model.point_groups)
    assert contact.n_pairs >= 3
    closing = _alphas_near_closure(model, contact)
    assert len(closing) > 10
    shown_closed = 0
    for alpha in closing:
        linear = shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=alpha)
        shown = delegate_shape(model, alpha)
        g_lin = linear[contact.lower, 1] - linear[contact.upper, 1]
        g_shown = shown[contact.lower, 1] - shown[contact.upper, 1]
        np.testing.assert_allclose(g_shown, contact_gap(g_lin), atol=1e-12)
        if np.all(g_lin <= TAU):
            _, aperture = lip_measures(shown, feature_points=model.feature_points)
            assert aperture == pytest.approx(0.0, abs=1e-12)
            shown_closed += 1
    assert shown_closed > 0


def test_the_faps_are_the_displacements_of_the_delegates_feature_points(demo_model):
    model = demo_model
    contact = lip_contact_pairs(X0=model.X0, point_groups=model.point_groups)
    neutral_alpha = np.asarray(model.contract.neutral_alpha)
    mapping = fap_mapping(
        X0=model.X0,
        M_X=model.M_X,
        feature_points=model.feature_points,
        neutral_alpha=neutral_alpha,
        given_fapu_cm=model.fapu_cm,
        contact=contact,
    )
    assert mapping.contact is not None
    fp = model.feature_points
    flip = np.array([1.0, -1.0, -1.0])  # facecodec head axes -> MPEG axes
    neutral = delegate_shape(model, neutral_alpha) * flip
    table = {4: ("2.2", 1, -1), 5: ("2.3", 1, +1), 3: ("2.1", 1, -1)}
    moved = 0
    for alpha in _alphas_near_closure(model, contact):
        faps = faps_from_parameters(mapping, alpha=alpha, rotation=np.zeros(3))
        shape = delegate_shape(model, alpha) * flip
        linear = shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=alpha) * flip
        for number, (label, axis, sign) in table.items():
            expected = (
                sign * (shape[fp[label], axis] - neutral[fp[label], axis]) * 1024 / mapping.fapu_cm["MNS0"]
            )
            assert faps[number] == pytest.approx(expected, rel=1e-9, abs=1e-9)
        moved += abs(shape[fp["2.3"], 1] - linear[fp["2.3"], 1]) > 1e-6
    assert moved > 0  # the contact rule did change some of these FAPs
    at_neutral = faps_from_parameters(mapping, alpha=neutral_alpha, rotation=np.zeros(3))
    assert all(abs(v) < 1e-9 for v in at_neutral.values())
