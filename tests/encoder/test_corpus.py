import json
import shutil

import numpy as np
import pytest

from encoder.corpus import CorpusError, CorpusWriter, load_image, read_corpus
from tests.helpers.factories import TINY_CAMERA, write_tiny_corpus


@pytest.fixture()
def corpus_dir(tmp_path):
    write_tiny_corpus(tmp_path / "c")
    return tmp_path / "c"


def edit_manifest(root, change):
    path = root / "manifest.json"
    manifest = json.loads(path.read_text())
    change(manifest)
    path.write_text(json.dumps(manifest))


def test_round_trip(corpus_dir):
    corpus = read_corpus(corpus_dir)
    assert corpus.speaker_id == "tiny"
    assert corpus.n_points == 5
    assert corpus.intrinsics == TINY_CAMERA
    assert corpus.point_groups == {"jaw": (2, 3, 4), "lips": (0, 1)}
    assert corpus.feature_points == {"8.3": 0}
    assert corpus.visemes.points.shape == (12, 5, 3)
    seq = corpus.sequence("seq")
    assert seq.n_frames == 3 and seq.marked_points == (0, 1, 2, 3)
    assert np.isnan(seq.points[:, 4]).all()
    assert seq.extras["controls"].shape == (3, 6)
    assert load_image(seq.frame_paths[0]).shape == (48, 64, 3)
    assert corpus.fapu_cm == {"ES0": 6.0}
    assert not corpus.visemes.points.flags.writeable
    with pytest.raises(KeyError, match="no sequence named 'nope'"):
        corpus.sequence("nope")


def test_png_images_are_lossless(tmp_path):
    corpus = write_tiny_corpus(tmp_path / "c", seed=4)
    rng = np.random.default_rng(4)
    first = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)  # the writer's first image
    rng.normal(size=(5, 3))
    np.testing.assert_array_equal(load_image(corpus.visemes.image_paths[0]), first)


def test_writer_never_leaves_a_partial_corpus(tmp_path):
    writer = CorpusWriter(tmp_path / "c", speaker_id="x", intrinsics=TINY_CAMERA, points=[])
    with pytest.raises(CorpusError, match="points is empty"):
        writer.finish()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda m: m.update(format_version=2), "unsupported format_version 2"),
        (lambda m: m.update(format="zip"), "format must be 'facecodec-enrolment-corpus'"),
        (lambda m: m.update(units="mm"), "units must be 'cm'"),
        (lambda m: m.update(colour="red"), r"unknown fields \['colour'\]"),
        (
            lambda m: m["visemes"].update(
                labels=m["visemes"]["labels"][:11], images=m["visemes"]["images"][:11]
            ),
            r"too few visemes \(11\); at least 12",
        ),
        (lambda m: m["visemes"]["labels"].append("extra"), "has 12 visemes, visemes.labels has 13"),
        (lambda m: m["points"].pop(), "has 5 points per viseme, the manifest lists 4"),
        (lambda m: m["points"][1].update(name="p0"), "point name 'p0' appears twice"),
        (
            lambda m: m["points"][1].update(feature_point="8.3"),
            "feature point 8.3 is given to two points",
        ),
        (lambda m: m["points"][1].update(feature_point="lip"), "must look like '8.3'"),
        (lambda m: m["visemes"].update(points="../outside.npy"), "leaves the corpus folder"),
        (lambda m: m["visemes"].update(points="/etc/passwd"), "leaves the corpus folder"),
        (
            lambda m: m["visemes"].update(points="visemes/missing.npy"),
            "visemes/missing.npy: file is missing",
        ),
        (lambda m: m["visemes"]["images"].pop(), "lists 11 images for 12 visemes"),
        (
            lambda m: m["sequences"][0].update(marked_points=[0, 1, 2, 3, 4]),
            "NaN or infinite values at marked points",
        ),
        (lambda m: m["sequences"][0].update(marked_points=[0, 9]), "distinct indices in"),
        (lambda m: m["sequences"][0].update(fps=-1), "fps must be in"),
        (
            lambda m: m["sequences"].append(dict(m["sequences"][0])),
            "sequence name 'seq' appears twice",
        ),
        (
            lambda m: m["sequences"][0]["frames"].pop(),
            "has 3 frames, sequences\\[0\\].frames lists 2",
        ),
        (lambda m: m.update(fapu_cm={"XX": 1.0}), "unknown FAPU 'XX'"),
        (lambda m: m.update(fapu_cm={"ES0": -1}), "fapu_cm.ES0 must be a positive number"),
        (lambda m: m["camera"].update(fx=0), "focal lengths must be positive"),
        (lambda m: m.update(speaker_id="a/b"), "speaker_id must be"),
    ],
)
def test_manifest_errors(corpus_dir, change, message):
    edit_manifest(corpus_dir, change)
    with pytest.raises(CorpusError, match=message):
        read_corpus(corpus_dir)


def test_wrong_shape_nan_and_bad_array_files(corpus_dir):
    np.save(corpus_dir / "visemes/poses.npy", np.zeros((12, 5)))
    with pytest.raises(CorpusError, match=r"visemes/poses.npy: expected shape \(12, 6\), got \(12, 5\)"):
        read_corpus(corpus_dir)
    poses = np.zeros((12, 6))
    poses[3, 2] = np.nan
    np.save(corpus_dir / "visemes/poses.npy", poses)
    with pytest.raises(CorpusError, match="visemes/poses.npy: contains NaN"):
        read_corpus(corpus_dir)
    (corpus_dir / "visemes/poses.npy").write_bytes(b"\x80\x04\x95 not an array")
    with pytest.raises(CorpusError, match="visemes/poses.npy: not a valid .npy array"):
        read_corpus(corpus_dir)
    np.save(corpus_dir / "visemes/poses.npy", np.array([{"a": 1}] * 12), allow_pickle=True)
    with pytest.raises(CorpusError, match=r"dtype \|O holds Python objects \(a pickle\)"):
        read_corpus(corpus_dir)


def test_image_errors(corpus_dir):
    corpus = read_corpus(corpus_dir)
    image = corpus.visemes.image_paths[4]
    image.write_bytes(b"not a png")
    with pytest.raises(CorpusError, match=r"000_v0.png|004_v4.png: image does not decode"):
        read_corpus(corpus_dir)
    assert read_corpus(corpus_dir, check_images=False).speaker_id == "tiny"
    import cv2

    cv2.imwrite(str(image), np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(CorpusError, match="image is 10x10, camera is 64x48"):
        read_corpus(corpus_dir)
    image.unlink()
    with pytest.raises(CorpusError, match="004_v4.png: file is missing"):
        read_corpus(corpus_dir)


def test_missing_folder_and_manifest(tmp_path):
    with pytest.raises(CorpusError, match="corpus folder does not exist"):
        read_corpus(tmp_path / "nope")
    with pytest.raises(CorpusError, match=r"manifest.json: not at the top of the corpus \(found: nothing\)"):
        read_corpus(tmp_path)
    # A zip of the folder instead of its contents: the message says where the manifest is.
    (tmp_path / "alice").mkdir()
    (tmp_path / "alice" / "manifest.json").write_text("{}")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(
        CorpusError, match=r"found: alice/, notes.txt\); alice/manifest.json is one folder deeper"
    ):
        read_corpus(tmp_path)
    (tmp_path / "manifest.json").write_text("[1, 2")
    with pytest.raises(CorpusError, match="manifest.json: not valid JSON"):
        read_corpus(tmp_path)


def test_symlinks_are_refused(corpus_dir, tmp_path):
    outside = tmp_path / "secret.npy"
    shutil.copy(corpus_dir / "visemes/poses.npy", outside)
    (corpus_dir / "visemes/poses.npy").unlink()
    (corpus_dir / "visemes/poses.npy").symlink_to(outside)
    with pytest.raises(CorpusError, match="symbolic links are not allowed"):
        read_corpus(corpus_dir)


def test_writer_refuses_an_existing_target(corpus_dir):
    with pytest.raises(FileExistsError):
        CorpusWriter(corpus_dir, speaker_id="x", intrinsics=TINY_CAMERA, points=[])


def make_zip(path, members):
    import zipfile

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


def corpus_members(root, prefix=""):
    return {prefix + str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_unpack_zip_and_tar_archives(corpus_dir, tmp_path):
    import tarfile

    from encoder.corpus import unpack_corpus_archive

    archive = make_zip(tmp_path / "c.zip", corpus_members(corpus_dir))
    out = unpack_corpus_archive(archive, tmp_path / "from-zip")
    assert read_corpus(out).speaker_id == "tiny"
    tar_path = tmp_path / "c.tar.gz"
    with tarfile.open(tar_path, "w:gz") as tf:
        tf.add(corpus_dir, arcname="tiny-corpus")  # inside one top folder
    out = unpack_corpus_archive(tar_path, tmp_path / "from-tar")
    assert read_corpus(out).visemes.points.shape == (12, 5, 3)
    assert not (tmp_path / "from-tar.partial").exists()


@pytest.mark.parametrize(
    ("members", "message"),
    [
        ({"../evil.txt": b"x"}, "leaves the corpus folder"),
        ({"/etc/evil": b"x"}, "leaves the corpus folder"),
        ({"big.bin": b"\0" * (12 << 20)}, "compression ratio above 10"),
    ],
)
def test_unsafe_archives_are_refused_and_leave_nothing(tmp_path, members, message):
    from encoder.corpus import unpack_corpus_archive

    archive = make_zip(tmp_path / "bad.zip", members)
    with pytest.raises(CorpusError, match=message):
        unpack_corpus_archive(archive, tmp_path / "out", max_ratio=10)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.zip"]


def test_archive_limits_and_bad_archives(corpus_dir, tmp_path):
    import tarfile

    from encoder.corpus import unpack_corpus_archive

    archive = make_zip(tmp_path / "c.zip", corpus_members(corpus_dir))
    with pytest.raises(CorpusError, match="more than 5 members"):
        unpack_corpus_archive(archive, tmp_path / "o1", max_members=5)
    with pytest.raises(CorpusError, match="unpacks to more than 1000 bytes"):
        unpack_corpus_archive(archive, tmp_path / "o2", max_bytes=1000)
    (tmp_path / "junk.zip").write_bytes(b"PK not really")
    with pytest.raises(CorpusError, match="not a zip or tar archive"):
        unpack_corpus_archive(tmp_path / "junk.zip", tmp_path / "o3")
    tar_path = tmp_path / "link.tar"
    with tarfile.open(tar_path, "w") as tf:
        info = tarfile.TarInfo("manifest.json")
        info.type = tarfile.SYMTYPE
        info.linkname = "/etc/passwd"
        tf.addfile(info)
    with pytest.raises(CorpusError, match="is not a regular file"):
        unpack_corpus_archive(tar_path, tmp_path / "o4")
    broken = make_zip(tmp_path / "broken.zip", {"manifest.json": b"{}"})
    with pytest.raises(CorpusError, match="format must be"):
        unpack_corpus_archive(broken, tmp_path / "o5")
    assert not any(p.name.startswith("o") for p in tmp_path.iterdir())


def test_packed_corpus_archives_unpack_to_the_same_corpus(small_demo_corpus, tmp_path):
    from encoder.corpus import pack_corpus_archive, unpack_corpus_archive

    for sequences in (True, False):
        archive = tmp_path / f"corpus-{sequences}.zip"
        archive.write_bytes(pack_corpus_archive(small_demo_corpus.root, sequences=sequences))
        unpacked = read_corpus(unpack_corpus_archive(archive, tmp_path / f"unpacked-{sequences}"))
        assert unpacked.visemes.labels == small_demo_corpus.visemes.labels
        np.testing.assert_array_equal(unpacked.visemes.points, small_demo_corpus.visemes.points)
        assert [s.name for s in unpacked.sequences] == (
            [s.name for s in small_demo_corpus.sequences] if sequences else []
        )


def test_texture_coordinates_outside_the_unit_square_are_refused(corpus_dir):
    (corpus_dir / "mesh").mkdir(exist_ok=True)
    np.save(corpus_dir / "mesh/t.npy", np.array([[0, 1, 2]], dtype=np.int32))
    uv = np.full((5, 2), 0.5)
    np.save(corpus_dir / "mesh/uv.npy", uv)
    edit_manifest(corpus_dir, lambda m: m.update(mesh={"triangles": "mesh/t.npy", "uv": "mesh/uv.npy"}))
    assert read_corpus(corpus_dir).uv.shape == (5, 2)
    uv[2, 1] = 1.5
    np.save(corpus_dir / "mesh/uv.npy", uv)
    with pytest.raises(CorpusError, match=r"mesh/uv.npy: texture coordinates must be in \[0, 1\]"):
        read_corpus(corpus_dir)


def write_mouth(root, *, points=None, triangles=None, colours=None):
    (root / "mouth").mkdir(exist_ok=True)
    pts = (
        np.array([[-1.0, 0.0, 0.5], [1.0, 0.0, 0.5], [0.0, 0.5, 1.5], [0.0, -0.5, 1.5]])
        if points is None
        else points
    )
    np.save(root / "mouth/p.npy", pts)
    np.save(
        root / "mouth/t.npy",
        np.array([[0, 1, 2], [0, 1, 3]], dtype=np.int32) if triangles is None else triangles,
    )
    np.save(root / "mouth/c.npy", np.full((len(pts), 3), 200, dtype=np.uint8) if colours is None else colours)
    section = {"points": "mouth/p.npy", "triangles": "mouth/t.npy", "colours": "mouth/c.npy"}
    edit_manifest(root, lambda m: m.update(mouth_interior=section))


def test_the_optional_mouth_interior_is_read_and_written(corpus_dir, tmp_path):
    assert read_corpus(corpus_dir).mouth_interior is None
    write_mouth(corpus_dir)
    corpus = read_corpus(corpus_dir)
    m = corpus.mouth_interior
    assert m is not None and m.points.shape == (4, 3) and m.colours.dtype == np.uint8
    assert not m.points.flags.writeable
    writer = CorpusWriter(
        tmp_path / "again",
        speaker_id="again",
        intrinsics=corpus.intrinsics,
        points=corpus.points,
        mouth_interior=m,
        jpeg_quality=None,
    )
    for label, points, pose, path in zip(
        corpus.visemes.labels,
        corpus.visemes.points,
        corpus.visemes.poses,
        corpus.visemes.image_paths,
        strict=True,
    ):
        writer.add_viseme(label=label, points=points, pose=pose, image=load_image(path))
    again = writer.finish().mouth_interior
    assert again is not None
    np.testing.assert_array_equal(again.points, m.points)
    np.testing.assert_array_equal(again.triangles, m.triangles)
    np.testing.assert_array_equal(again.colours, m.colours)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"triangles": np.array([[0, 1, 7]], dtype=np.int32)},
            r"mouth/t.npy: needs triangles with indices in \[0, 4\)",
        ),
        ({"colours": np.full((4, 3), 300, dtype=np.int32)}, r"mouth/c.npy: colours must be 8-bit RGB"),
        ({"colours": np.full((3, 3), 9, dtype=np.uint8)}, r"mouth/c.npy: expected shape \(4, 3\)"),
        ({"points": np.full((4, 3), 900.0)}, r"mouth/p.npy: coordinates beyond"),
        ({"points": np.array([[0.0, 0.0, np.nan]] * 4)}, "mouth/p.npy: contains NaN"),
    ],
)
def test_a_bad_mouth_interior_is_refused_by_file(corpus_dir, kwargs, message):
    write_mouth(corpus_dir, **kwargs)
    with pytest.raises(CorpusError, match=message):
        read_corpus(corpus_dir)


def test_a_mouth_interior_with_unknown_fields_is_refused(corpus_dir):
    write_mouth(corpus_dir)
    edit_manifest(corpus_dir, lambda m: m["mouth_interior"].update(normals="mouth/n.npy"))
    with pytest.raises(CorpusError, match="mouth_interior.*unknown fields.*normals"):
        read_corpus(corpus_dir)
