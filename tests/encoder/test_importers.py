"""The hold-out generator's speaker folders imported as enrolment corpora (``facecodec-import``)."""

from __future__ import annotations

import numpy as np
import pytest

from encoder.corpus import CorpusError, read_corpus
from encoder.importers.cli import main as import_main
from encoder.importers.holdout import import_holdout_speaker
from encoder.metrics import lip_measures
from proto.camera import camera_from_head


@pytest.fixture(scope="module")
def imported(outside_speaker, tmp_path_factory):
    return import_holdout_speaker(outside_speaker, tmp_path_factory.mktemp("imported") / "corpus")


def test_the_imported_corpus_puts_every_point_where_the_generator_does(outside_speaker, imported):
    truth = np.load(outside_speaker / "sequence" / "truth.npz")
    seq = imported.sequence("conversation")
    camera = np.array(
        [
            camera_from_head(seq.points[f], translation=seq.poses[f, :3], rotation=seq.poses[f, 3:])
            for f in range(250)
        ]
    )
    np.testing.assert_allclose(camera, truth["world_points"], atol=1e-9)
    # Our head frame: y down, z into the head, so a frontal pose has a rotation near zero.
    assert np.abs(imported.visemes.poses[:, 3:]).max() < 0.2
    assert imported.generator["lower_lip_edge_relabelled"] == 19
    fp = imported.feature_points
    points = imported.visemes.points[0]
    assert points[fp["8.3"], 0] > 0 > points[fp["8.4"], 0]  # 8.3 is the speaker's left, +x
    # Lip measures agree with the generator's own (its metrics.py definition).
    ours = np.array([lip_measures(p, feature_points=fp) for p in seq.points])
    np.testing.assert_allclose(ours[:, 0], truth["lip_width"], atol=1e-9)
    np.testing.assert_allclose(ours[:, 1], truth["lip_aperture"], atol=1e-9)
    # The slit's two edges: every lower-lip edge vertex lies in lip_lower and lip_inner.
    groups = imported.point_groups
    assert len(groups["lip_inner"]) == 40 and set(groups["lip_inner"]) <= set(groups["lips"])


def test_the_coarser_topology_keeps_the_lips_and_a_closed_surface(outside_speaker, tmp_path):
    coarse = import_holdout_speaker(outside_speaker, tmp_path / "corpus", drop_rows=True)
    full = np.load(outside_speaker / "mesh.npz")
    assert 400 < coarse.n_points < len(full["neutral"])
    triangles = coarse.triangles
    assert triangles.min() >= 0 and triangles.max() < coarse.n_points
    assert set(np.unique(triangles)) == set(range(coarse.n_points))  # no vertex left out
    inner = coarse.point_groups["lip_inner"]
    assert len(inner) == 40  # the slit's rows are kept whole
    upper, lower = set(coarse.point_groups["lip_upper"]), set(coarse.point_groups["lip_lower"])
    slit_upper = (set(inner) & upper) - lower
    slit_lower = (set(inner) & lower) - upper
    joined = [t for t in triangles.tolist() if set(t) & slit_upper and set(t) & slit_lower]
    assert joined == []  # no triangle closes the mouth


def test_a_broken_folder_is_refused_by_name_and_nothing_is_left(outside_speaker, tmp_path):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(outside_speaker, broken)
    (broken / "enrolment" / "img_003.png").unlink()
    with pytest.raises(CorpusError, match="img_"):
        import_holdout_speaker(broken, tmp_path / "corpus")
    assert not (tmp_path / "corpus").exists() and not (tmp_path / "corpus.partial").exists()
    (broken / "mesh.npz").unlink()
    assert import_main(["holdout", str(broken), str(tmp_path / "corpus")]) == 2
    assert not (tmp_path / "corpus").exists()


def test_the_command_writes_a_valid_corpus(outside_speaker, tmp_path, capsys):
    assert import_main(["holdout", str(outside_speaker), str(tmp_path / "c"), "--speaker-id", "o-106"]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "c")
    corpus = read_corpus(tmp_path / "c")
    assert corpus.speaker_id == "o-106" and len(corpus.visemes.labels) == 55
    # Images are copied byte for byte.
    assert (
        corpus.visemes.image_paths[0].read_bytes()
        == (outside_speaker / "enrolment" / "img_000.png").read_bytes()
    )


def test_the_mouth_interior_comes_along_in_our_head_frame(outside_speaker, imported):
    mesh = np.load(outside_speaker / "mesh.npz")
    m = imported.mouth_interior
    assert m is not None and m.points.shape == mesh["interior_neutral"].shape
    np.testing.assert_allclose(m.points, mesh["interior_neutral"] * [1.0, -1.0, -1.0])
    np.testing.assert_array_equal(m.triangles, mesh["interior_triangles"])
    assert np.abs(m.colours / 255.0 - mesh["interior_colors"]).max() <= 0.5 / 255.0 + 1e-9
    # Behind the lips (our z points into the head).
    lips = list(imported.point_groups["lips"])
    assert np.median(m.points[:, 2]) > np.asarray(imported.visemes.points)[0][lips, 2].mean()
