import numpy as np
import pytest

from encoder.metrics import oracle_floor, rms_3d_error
from encoder.modelling.build import build_geometric_model
from proto.artifact import ArtifactError
from proto.geometry import fit_alpha_least_squares, shape_from_alpha
from transport.artifact_files import load_artifact, save_artifact


def test_demo_model_build(small_demo_corpus, tmp_path):
    model, report = build_geometric_model(small_demo_corpus)
    assert report.parameter_names == ("jaw1", "lips1", "lips2", "lips3", "jaw2", "lar1")
    assert 0.93 <= report.variance_explained[-1] <= 0.99
    assert report.training_rms_cm < 0.06
    assert model.n_points == small_demo_corpus.n_points
    assert model.alpha_training.shape == (55, 6)
    assert model.feature_points["8.3"] == small_demo_corpus.feature_points["8.3"]
    assert model.metadata["geometry"]["variance_explained"][-1] == pytest.approx(
        report.variance_explained[-1], abs=1e-6
    )
    again, _ = build_geometric_model(small_demo_corpus)
    assert again.version_id == model.version_id  # the same corpus always gives the same model id

    path = save_artifact(tmp_path / "m.fcmodel", model)
    loaded = load_artifact(path)
    assert loaded.version_id == model.version_id
    assert [p.name for p in tmp_path.iterdir()] == ["m.fcmodel"]  # no temporary left behind
    with pytest.raises(ArtifactError, match="does not exist"):
        load_artifact(tmp_path / "missing.fcmodel")


def test_heldout_visemes_are_reconstructed_close_to_the_training_error(small_demo_corpus):
    order = np.random.default_rng(0).permutation(55)
    test, train = order[:11], order[11:]
    model, report = build_geometric_model(small_demo_corpus, viseme_indices=train)
    truth = small_demo_corpus.visemes.points[test]
    alpha = fit_alpha_least_squares(X0=model.X0, M_X=model.M_X, shape=truth)
    heldout = rms_3d_error(shape_from_alpha(X0=model.X0, M_X=model.M_X, alpha=alpha), truth)
    assert heldout.mean() < 3 * report.training_rms_cm
    assert heldout.mean() < 0.1


def test_oracle_floor_on_the_sequences_is_small_but_not_zero(small_demo_corpus):
    model, _ = build_geometric_model(small_demo_corpus)
    for seq in small_demo_corpus.sequences:
        rms, _ = oracle_floor(X0=model.X0, M_X=model.M_X, points_head=seq.points, poses=seq.poses)
        assert 0.005 < rms.mean() < 0.1


def test_alignment_option_keeps_a_head_frame_corpus_in_place(small_demo_corpus):
    plain, _ = build_geometric_model(small_demo_corpus)
    aligned, report = build_geometric_model(small_demo_corpus, align=True)
    assert np.abs(np.asarray(aligned.X0) - np.asarray(plain.X0)).max() < 0.01
    assert 0.93 <= report.variance_explained[-1] <= 0.99
