"""Archives are read within bounds before any library reads a header whole: GNU long names and
pax headers, a zip end record that lies about its directory, names too long or too deep. The
bombs here declare 64 MB; the 1 GiB replays are in the benchmark, under an address-space limit.
Refusals are short and name no server folder."""

from __future__ import annotations

import io
import tarfile
import tracemalloc
import zipfile
from pathlib import Path

import pytest

from encoder.corpus import CorpusError, unpack_corpus_archive
from tests.helpers import hostile

DECLARED = 64 << 20


def header_bomb(path: Path, kind: bytes) -> Path:
    """A tar.gz whose first header (GNU long name ``L`` or pax ``x``) declares 64 MB of data."""
    return hostile.header_bomb(path, kind, declared=DECLARED)


@pytest.mark.parametrize(("kind", "what"), [(b"L", "GNU long name"), (b"x", "pax header")])
def test_a_header_bomb_is_refused_having_read_one_header(tmp_path: Path, kind: bytes, what: str) -> None:
    bomb = header_bomb(tmp_path / "bomb.tar.gz", kind)
    assert bomb.stat().st_size < 1 << 20  # small on the wire
    tracemalloc.start()
    try:
        with pytest.raises(CorpusError, match=f"a member header of {DECLARED} bytes") as info:
            unpack_corpus_archive(bomb, tmp_path / "out", label="corpus upload")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 << 20, f"{what}: {peak} bytes allocated"  # not the declared 64 MB
    assert len(str(info.value)) < 200 and str(tmp_path) not in str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bomb.tar.gz"]


def _zip(path: Path, n: int) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        for i in range(n):
            zf.writestr(f"f{i:04d}.txt", b"x")
    return path


def _lie_about_the_count(path: Path, count: int) -> None:
    data = bytearray(path.read_bytes())
    end = data.rfind(b"PK\x05\x06")
    data[end + 8 : end + 12] = count.to_bytes(2, "little") * 2
    path.write_bytes(bytes(data))


def test_a_zip_end_record_that_lies_about_its_directory_is_refused(tmp_path: Path) -> None:
    lying = _zip(tmp_path / "lying.zip", 300)
    _lie_about_the_count(lying, 1)
    with pytest.raises(CorpusError, match="more than 50 members"):
        unpack_corpus_archive(lying, tmp_path / "o1", max_members=50)  # counted, not declared
    with pytest.raises(CorpusError, match="end record declares 1 entries, the directory holds 300"):
        unpack_corpus_archive(lying, tmp_path / "o2", max_members=1000)


def test_a_lying_end_record_over_a_large_directory_is_refused_within_bounds(tmp_path: Path) -> None:
    # The outside test's zip: an end record of 1 entry over a directory of millions (here
    # 600,000 entries, 32 MB); refused having counted past the member limit, not having read it.
    lying = hostile.lying_zip(tmp_path / "lying.zip", entries=600_000)
    tracemalloc.start()
    try:
        with pytest.raises(CorpusError, match="more than 20000 members"):
            unpack_corpus_archive(lying, tmp_path / "out", max_members=20_000)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 16 << 20, f"{peak} bytes allocated for a {lying.stat().st_size}-byte directory"


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("a/" * 40 + "f.txt", "is more than 16 folders deep"),
        ("n" * 3000, "a member name of 3000 bytes"),
    ],
)
@pytest.mark.parametrize("kind", ["zip", "tar"])
def test_names_too_deep_or_too_long_are_refused_in_short(tmp_path: Path, name: str, message: str, kind: str):
    path = tmp_path / f"names.{kind}"
    if kind == "zip":
        with zipfile.ZipFile(path, "w") as zf:
            zf.writestr(name, b"x")
    else:
        with tarfile.open(path, "w", format=tarfile.GNU_FORMAT) as tf:
            info = tarfile.TarInfo(name)
            info.size = 1
            tf.addfile(info, io.BytesIO(b"x"))
    with pytest.raises(CorpusError, match=message) as info:
        unpack_corpus_archive(path, tmp_path / "out")
    assert len(str(info.value)) < 300


def test_a_corpus_refusal_names_files_inside_the_corpus_only(tmp_path: Path) -> None:
    path = tmp_path / "c.zip"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("manifest.json", b"not json")
    with pytest.raises(CorpusError) as info:
        unpack_corpus_archive(path, tmp_path / "deep" / "out")
    assert "manifest.json" in str(info.value) and str(tmp_path) not in str(info.value)


def test_a_tar_gz_cut_short_of_its_trailer_is_refused(tmp_path: Path) -> None:
    from tests.helpers.factories import write_tiny_corpus

    write_tiny_corpus(tmp_path / "c")
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as tf:
        tf.add(tmp_path / "c", arcname="corpus")
    data = buffer.getvalue()
    (tmp_path / "whole.tar.gz").write_bytes(data)
    assert unpack_corpus_archive(tmp_path / "whole.tar.gz", tmp_path / "o1").is_dir()
    (tmp_path / "cut.tar.gz").write_bytes(data[:-6])  # the members whole, the CRC and size gone
    with pytest.raises(CorpusError, match="cut.tar.gz: corrupt archive"):
        unpack_corpus_archive(tmp_path / "cut.tar.gz", tmp_path / "o2")
