import numpy as np
import pytest

from encoder.corpus import load_image, read_corpus
from encoder.demo import face, speech
from encoder.demo.generate import DemoSpeaker
from encoder.metrics import lip_measures
from proto.camera import camera_from_head, project_points


@pytest.fixture(scope="module")
def anatomy_points():
    anatomy = face.FaceAnatomy()
    return anatomy, face.model_points(anatomy)


def test_model_point_set_matches_the_paper(anatomy_points):
    anatomy, points = anatomy_points
    assert 250 <= len(points.names) <= 400  # a few hundred fleshpoints ...
    assert 26 <= len(points.groups["lips"]) <= 34  # ... plus about 30 lip points
    for fp in ["8.1", "8.2", "8.3", "8.4", "2.1", "2.2", "2.3", "2.4", "2.5", "9.3", "9.15"]:
        assert fp in points.feature_points
    rest = points.points.rest_positions(anatomy)
    width, _ = lip_measures(rest, feature_points=points.feature_points)
    assert 4.5 <= width <= 5.5  # mouth about 5 cm wide
    assert rest[:, 1].min() < anatomy.nose_tip_y and rest[:, 1].max() > anatomy.larynx_y  # nose to throat
    assert np.ptp(rest[:, 0]) > 11.0  # cheek to cheek


def test_neutral_mouth_is_closed_and_jaw_opening_opens_it(anatomy_points):
    anatomy, points = anatomy_points
    fp = points.feature_points
    _, closed = lip_measures(face.articulate(anatomy, points.points, np.zeros(6)), feature_points=fp)
    _, open_ = lip_measures(
        face.articulate(anatomy, points.points, speech.viseme_target("a")), feature_points=fp
    )
    assert closed < 1e-9
    assert 1.0 < open_ < 2.5


def test_lips_never_interpenetrate(anatomy_points):
    anatomy, points = anatomy_points
    rng = np.random.default_rng(3)
    upper = [i for i, n in enumerate(points.names) if n.startswith("upper_inner")]
    lower = [points.names.index(points.names[i].replace("upper", "lower")) for i in upper]
    for controls in rng.uniform(-1.0, 1.0, (300, 6)):
        shape = face.articulate(anatomy, points.points, controls)
        assert np.all(shape[lower, 1] - shape[upper, 1] >= -1e-9), controls


def test_articulation_is_nonlinear(anatomy_points):
    anatomy, points = anatomy_points
    for k in range(6):
        c = np.zeros(6)
        c[k] = 1.0
        full = face.articulate(anatomy, points.points, c)
        half = face.articulate(anatomy, points.points, c / 2)
        rest = face.articulate(anatomy, points.points, np.zeros(6))
        assert np.abs(full - rest - 2 * (half - rest)).max() > 0.01, face.CONTROL_NAMES[k]


def test_dense_surface_is_denser_than_the_model(anatomy_points):
    anatomy, points = anatomy_points
    dense = face.dense_mesh(anatomy)
    skin = dense.points.layer == 0
    assert skin.sum() > 4 * len(points.names)
    assert set(np.unique(dense.points.layer)) == {0, 1, 2, 3}  # skin, teeth, cavity


def test_rendered_frame_shows_the_face_where_the_model_projects():
    with DemoSpeaker(0, supersample=1) as speaker:
        rng = np.random.default_rng(0)
        pose = np.array([0.0, -2.0, 28.0, 0.0, 0.0, 0.0])
        image = speaker.render(speech.viseme_target("a"), pose, time_s=0.0, rng=rng)
        shape = speaker.model_shape(speech.viseme_target("a"))
    uv = project_points(camera_from_head(shape, translation=pose[:3], rotation=pose[3:]), speaker.intrinsics)
    assert np.all((uv > 0) & (uv < [640, 480]))
    fp = speaker.model.feature_points
    inside = np.round((uv[fp["2.2"]] + uv[fp["2.3"]]) / 2).astype(int)
    cheek = np.round(uv[fp["8.3"]] + [60, -40]).astype(int)
    mouth_value = image[inside[1], inside[0]].astype(float).mean()
    skin_value = image[cheek[1], cheek[0]].astype(float).mean()
    assert mouth_value < 0.6 * skin_value  # the open mouth shows the dark cavity
    assert image[5, 5].mean() < 70  # background


def test_generated_corpus_is_valid_and_deterministic(small_demo_corpus, tmp_path):
    corpus = read_corpus(small_demo_corpus.root)
    assert len(corpus.visemes.labels) == 55
    assert {"a", "i", "u", "apa", "ufu", "neutral"} <= set(corpus.visemes.labels)
    tele = corpus.sequence("teleconference")
    assert len(tele.marked_points) == 14
    lips = set(corpus.point_groups["lips"])
    assert not lips & set(tele.marked_points)  # no beads on the lips
    head = corpus.sequence("headmotion")
    assert head.extras["controls"].shape == (12, 6)
    assert head.extras["lip_width_cm"].shape == (12, 1)
    image = load_image(corpus.visemes.image_paths[0])
    assert image.shape == (480, 640, 3)
    # Same seed, same 3D data.
    with DemoSpeaker(0) as speaker:
        rng = np.random.default_rng([0, 2024])
        _, controls = speech.viseme_controls(rng)
        deformation = face.random_deformation(rng, amplitude_cm=0.02)
        np.testing.assert_allclose(
            speaker.model_shape(controls[0], deformation=deformation), corpus.visemes.points[0]
        )


@pytest.mark.slow
def test_the_family_is_split_bead_free_and_varied(tmp_path):
    from encoder.demo import face, speech
    from encoder.demo.generate import (
        FAMILY_DEV_SEEDS,
        FAMILY_TEST_SEEDS,
        MIN_CLOSURES,
        _trajectory,
        demo_config,
        family_config,
        generate_demo_corpus,
    )

    assert not set(FAMILY_DEV_SEEDS) & set(FAMILY_TEST_SEEDS) and len(FAMILY_TEST_SEEDS) >= 6
    assert demo_config("test-5201").speaker_id == "test-5201" and demo_config("paper-a").beads == "paper"
    assert demo_config("demo-a").beads == "none" and demo_config("demo-a").look == "photographic"
    with pytest.raises(ValueError, match="unknown demo speaker 'test-1'"):
        demo_config("test-1")
    with pytest.raises(ValueError, match="none of FAMILY_DEV_SEEDS"):
        family_config(7)
    # The meeting speakers are a third set, disjoint from both.
    from encoder.demo.generate import FAMILY_MEETING_SEEDS

    assert not set(FAMILY_MEETING_SEEDS) & (set(FAMILY_DEV_SEEDS) | set(FAMILY_TEST_SEEDS))
    assert demo_config("meet-7001").speaker_id == "meet-7001" and demo_config("meet-7001").beads == "none"
    with pytest.raises(ValueError, match="unknown demo speaker 'meet-5201'"):
        demo_config("meet-5201")
    # Faces within about 10 % of the reference; skin tones across the range.
    ref = face.FaceAnatomy()
    ita = []
    for seed in range(200):
        L, _, b = face.rgb_to_lab(face.FaceAnatomy.for_family(seed).skin_rgb)
        ita.append(np.degrees(np.arctan2(L - 50, b)))
    # Every ITA class of skin-appearance.md: > 55, 41-55, 28-41, 10-28, -30 to 10, < -30 degrees.
    classes = np.digitize(ita, [-30, 10, 28, 41, 55])
    assert set(classes.tolist()) == {0, 1, 2, 3, 4, 5}, np.bincount(classes)
    for seed in FAMILY_DEV_SEEDS + FAMILY_TEST_SEEDS:
        anatomy = face.FaceAnatomy.for_family(seed)
        for field in ("mouth_half_width", "face_half_width", "chin_y"):
            assert abs(getattr(anatomy, field) / getattr(ref, field) - 1) <= 0.1 + 1e-9, (seed, field)
        skin_lab, lip_lab = face.rgb_to_lab(anatomy.skin_rgb), face.rgb_to_lab(anatomy.lip_rgb)
        assert lip_lab[1] > skin_lab[1] + 5  # lips redder than the skin
    # Conversations have their lip closures.
    cfg = family_config(FAMILY_TEST_SEEDS[0])
    trajectory = _trajectory(cfg, np.random.default_rng(0), 250)
    assert speech.count_closures(trajectory) >= MIN_CLOSURES
    # A family corpus: no bead, enrolment poses within 4 degrees and 0.5 cm of their mean.
    corpus = generate_demo_corpus(tmp_path / "c", family_config(FAMILY_DEV_SEEDS[0], n_conversation_frames=3))
    assert corpus.generator["beads"] == "none" and corpus.generator["look"] == "photographic"
    poses = corpus.visemes.poses
    rest = poses.mean(axis=0)
    assert np.abs(poses[:, :3] - rest[:3]).max() <= 0.5
    assert np.degrees(np.abs(poses[:, 3:]).max()) <= 4.0
    assert [s.name for s in corpus.sequences] == ["conversation"]
    assert 24.0 <= rest[2] <= 32.0


def test_the_demo_speaker_command_lists_names_and_refuses_unknown_ones(capsys):
    from encoder.demo.cli import main

    assert main(["--list"]) == 0
    names = capsys.readouterr().out.split()
    assert {"demo-a", "demo-b", "paper-a"} <= set(names) and any(n.startswith("test-") for n in names)
    assert main(["nobody"]) == 2
    assert "unknown demo speaker 'nobody'" in capsys.readouterr().err
