"""The texture slot's parser: its optional detail image (issue 24) is checked like every array."""

from __future__ import annotations

import numpy as np
import pytest

from proto.artifact import AppearanceModel, ArtifactError
from proto.texture_slot import nearest_sample_map, parse_texture_slot, sample_uv

N_TRIANGLES, K = 2, 3


def slot(**extra: np.ndarray) -> AppearanceModel:
    m = 4
    return AppearanceModel(
        kind="tex_lin",
        params={"density_px": 4.0, "orientation": 1.0, "training_cost": 0.0, "explained_variance": 0.5},
        arrays={
            "sample_triangle": np.array([0, 0, 1, 1]),
            "barycentric": np.full((m, 3), 1 / 3),
            "samples_per_triangle": np.array([2.0, 2.0]),
            "I0": np.full((m, 3), 100.0),
            "M_I": np.zeros((m, 3, K)),
            **extra,
        },
    )


def test_a_slot_without_detail_parses_to_none():
    assert parse_texture_slot(slot(), n_triangles=N_TRIANGLES, n_params=K).detail is None


def test_a_detail_image_is_kept_read_only():
    detail = np.full((64, 64, 3), 128, np.uint8)
    parsed = parse_texture_slot(slot(detail=detail), n_triangles=N_TRIANGLES, n_params=K)
    assert parsed.detail is not None and parsed.detail.shape == (64, 64, 3)
    assert not parsed.detail.flags.writeable


@pytest.mark.parametrize(
    ("detail", "message"),
    [
        (np.zeros((64, 64, 3), np.float32), "uint8"),
        (np.zeros((64, 32, 3), np.uint8), r"\(D, D, 3\)"),
        (np.zeros((64, 64), np.uint8), r"\(D, D, 3\)"),
        (np.zeros((100, 100, 3), np.uint8), "side 100"),
    ],
)
def test_a_bad_detail_image_is_refused_by_name(detail, message):
    with pytest.raises(ArtifactError, match=f"texture slot tex_lin: detail.*{message}|{message}"):
        parse_texture_slot(slot(detail=detail), n_triangles=N_TRIANGLES, n_params=K)


def test_the_base_texture_takes_each_texel_from_the_nearest_sample():
    parsed = parse_texture_slot(slot(), n_triangles=N_TRIANGLES, n_params=K)
    triangles = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    uvs = sample_uv(parsed, triangles=triangles, uv=uv)
    np.testing.assert_allclose(uvs[0], [2 / 3, 1 / 3])  # centroid of triangle 0
    texels = nearest_sample_map(uvs, 8)
    assert texels.shape == (8, 8)
    assert texels[0, 7] in (0, 1) and texels[7, 0] in (2, 3)  # top right: triangle 0; bottom left: 1
