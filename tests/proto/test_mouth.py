"""proto.mouth: the inner lips' ring and halves that the encoder measures the mouth interior
against and the decoder draws it by."""

import numpy as np
import pytest

from proto.mouth import inner_lip_halves, inner_lip_ring


def _ellipse(n: int = 8) -> np.ndarray:
    """``n`` inner-lip points on an ellipse in the head frame (x to the speaker's left, y down),
    from the left corner (x = +2); the corners at indices 0 and n/2."""
    angle = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.c_[2.0 * np.cos(angle), 0.5 * np.sin(angle), np.zeros(n)]


def test_halves_follow_the_lip_groups_and_keep_the_corners_in_both():
    x0 = _ellipse()
    groups = {"lip_inner": list(range(8)), "lip_upper": [4, 5, 6, 7, 0], "lip_lower": [0, 1, 2, 3, 4]}
    upper, lower = inner_lip_halves(x0, groups)
    np.testing.assert_array_equal(np.sort(upper), [0, 4, 5, 6, 7])
    np.testing.assert_array_equal(np.sort(lower), [0, 1, 2, 3, 4])
    assert (np.diff(x0[upper, 0]) >= 0).all() and (np.diff(x0[lower, 0]) >= 0).all()  # right to left


def test_without_the_groups_the_halves_are_above_and_below_the_centroid():
    x0 = _ellipse()
    upper, lower = inner_lip_halves(x0, {"lip_inner": list(range(8))})
    assert set(upper) | set(lower) == set(range(8)) and not set(upper) & set(lower)
    assert (x0[upper, 1] <= 0.0).all() and (x0[lower, 1] > 0.0).all()
    assert (np.diff(x0[lower, 0]) >= 0).all()
    empty = inner_lip_halves(x0, {})
    assert empty[0].size == 0 and empty[1].size == 0


def test_the_ring_goes_around_the_mouth():
    x0 = _ellipse()
    order = np.random.default_rng(0).permutation(8)
    ring = inner_lip_ring(x0[order], {"lip_inner": list(range(8))})
    angles = np.unwrap(np.arctan2(x0[order][ring, 1], x0[order][ring, 0]))
    assert (np.diff(angles) > 0).all()
    assert inner_lip_ring(x0, {}).size == 0


def test_the_middle_height_is_the_lip_line_at_the_mouths_middle():
    """Not the mean over the half, which the corners pull up: the y along the half's polyline
    half-way across it, where the teeth are measured and drawn."""
    from proto.mouth import middle_height

    x0 = _ellipse()  # the lower half (y > 0): corners at y = 0, the middle at y = 0.5
    groups = {"lip_inner": list(range(8)), "lip_upper": [4, 5, 6, 7, 0], "lip_lower": [0, 1, 2, 3, 4]}
    upper, lower = inner_lip_halves(x0, groups)
    assert middle_height(x0, lower) == pytest.approx(0.5)
    assert middle_height(x0, upper) == pytest.approx(-0.5)
    assert x0[lower, 1].mean() < 0.4  # what the mean would have said
    lowered = x0.copy()
    lowered[2, 1] += 0.3  # the middle point 0.3 cm lower
    assert middle_height(lowered, lower) == pytest.approx(0.8)
