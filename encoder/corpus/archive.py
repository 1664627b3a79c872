"""Enrolment corpus archives: the bounded, safe unpacking of an uploaded ``.zip`` or ``.tar``
into a validated corpus folder, and packing a folder into one. An I/O adapter (files).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path
from typing import Any

from encoder.corpus.reader import read_corpus
from encoder.corpus.types import CorpusError

MAX_ARCHIVE_MEMBERS = 200_000
MAX_ARCHIVE_BYTES = 4 << 30
MAX_COMPRESSION_RATIO = 200
MAX_VALIDATION_S = 30.0  # the request's own bound on validating an unpacked corpus


def unpack_corpus_archive(
    archive: str | os.PathLike[str],
    destination: str | os.PathLike[str],
    *,
    max_members: int = MAX_ARCHIVE_MEMBERS,
    max_bytes: int = MAX_ARCHIVE_BYTES,
    max_ratio: int = MAX_COMPRESSION_RATIO,
    label: str | None = None,
    max_validation_s: float | None = MAX_VALIDATION_S,
) -> Path:
    """Safely unpack a zip or tar (optionally gzip/bzip2/xz) corpus archive, then validate it.

    The archive holds the corpus folder's contents, either at its top level or inside one top
    folder. Members are never trusted: absolute paths, ``..``, links, devices, more than
    ``max_members`` entries, more than ``max_bytes`` unpacked (counted while reading, not from the
    headers) or more than ``max_ratio`` times the archive's size (at least 1 MiB) are refused.
    The corpus is unpacked into ``<destination>.partial`` and renamed into place only once
    :func:`read_corpus` accepts it. Error messages name the archive ``label`` (default: its file
    name).

    Returns
    -------
    The corpus folder (``destination``).

    Raises
    ------
    CorpusError
        The archive is not a zip or tar, is unsafe, too large, or holds an invalid corpus.
    """
    import lzma
    import tarfile
    import zipfile
    import zlib

    source = Path(archive)
    target = Path(destination)
    if target.exists():
        raise FileExistsError(f"{target}: already exists")
    tmp = target.with_name(target.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    unpacker = _Unpacker(
        tmp,
        label=label or source.name,
        compressed=source.stat().st_size,
        max_members=max_members,
        max_bytes=max_bytes,
        max_ratio=max_ratio,
    )
    try:
        if zipfile.is_zipfile(source):
            unpacker.unpack_zip(source)
        elif tarfile.is_tarfile(source):
            unpacker.unpack_tar(source)
        else:
            raise CorpusError(f"{unpacker.label}: not a zip or tar archive")
        _validate_and_place(tmp, target, max_validation_s=max_validation_s)
        return target
    except CorpusError:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    except (
        OSError,
        EOFError,
        RuntimeError,
        NotImplementedError,
        ValueError,
        zipfile.BadZipFile,
        tarfile.TarError,
        zlib.error,
        lzma.LZMAError,
    ) as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _unpacking_error(exc, unpacker.label) from None


def _unpacking_error(exc: BaseException, label: str) -> BaseException:
    """What an archive's failure while unpacking is raised as: a full disk as itself (not the
    archive's fault: the service answers 507), anything else as a corrupt archive."""
    if isinstance(exc, FileExistsError):
        return exc
    if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return OSError(exc.errno, f"no space left on the device while unpacking {label}")
    return CorpusError(f"{label}: corrupt archive ({exc})")


def _validate_and_place(tmp: Path, target: Path, *, max_validation_s: float | None) -> None:
    """Validate the corpus unpacked into ``tmp`` (at its top, or inside its one top folder) and
    rename it to ``target``."""
    entries = list(tmp.iterdir())
    root = tmp
    if not (tmp / "manifest.json").exists() and len(entries) == 1 and entries[0].is_dir():
        root = entries[0]
    read_corpus(root, time_limit_s=max_validation_s)
    if root != tmp:
        inner = tmp.with_name(tmp.name + ".inner")
        os.replace(root, inner)
        shutil.rmtree(tmp)
        os.replace(inner, target)
    else:
        os.replace(tmp, target)


class _Unpacker:
    """Members of one archive into ``tmp``, never trusted (see :func:`unpack_corpus_archive`):
    the member and byte budgets are counted while reading, not taken from the headers."""

    def __init__(
        self, tmp: Path, *, label: str, compressed: int, max_members: int, max_bytes: int, max_ratio: int
    ) -> None:
        self.tmp, self.label, self.compressed = tmp, label, compressed
        self.max_members, self.max_bytes, self.max_ratio = max_members, max_bytes, max_ratio
        self.members_left, self.bytes_left = max_members, max_bytes

    def unpack_zip(self, source: Path) -> None:
        import zipfile

        # The entry count from the end record, before zipfile reads every entry into memory
        # (600,000 directory entries took 308 MB that way).
        declared = _zip_entry_count(source)
        if declared is not None and declared > self.max_members:
            raise CorpusError(f"{self.label}: more than {self.max_members} members ({declared})")
        with zipfile.ZipFile(source) as zf:
            for info in zf.infolist():
                path = self.place(info.filename)
                mode = info.external_attr >> 16
                if path is None or info.is_dir():
                    continue
                if mode and (mode & 0o170000) not in (0, 0o100000):
                    raise CorpusError(f"{self.label}: member {info.filename!r} is not a regular file")
                with zf.open(info) as stream:
                    self.copy(stream, path, info.filename)

    def unpack_tar(self, source: Path) -> None:
        import tarfile

        with tarfile.open(source) as tf:
            for member in tf:
                path = self.place(member.name)
                if path is None or member.isdir():
                    continue
                if not member.isfile():
                    raise CorpusError(f"{self.label}: member {member.name!r} is not a regular file")
                extracted = tf.extractfile(member)
                if extracted is None:
                    raise CorpusError(f"{self.label}: member {member.name!r} cannot be read")
                with extracted:
                    self.copy(extracted, path, member.name)

    def place(self, name: str) -> Path | None:
        """Where member ``name`` goes (``None``: the archive's top itself)."""
        parts = [p for p in name.replace("\\", "/").split("/") if p not in ("", ".")]
        if not parts:
            return None
        if name.startswith(("/", "\\")) or ".." in parts or ":" in parts[0]:
            raise CorpusError(f"{self.label}: member {name!r} leaves the corpus folder")
        self.members_left -= 1
        if self.members_left < 0:
            raise CorpusError(f"{self.label}: more than {self.max_members} members")
        return self.tmp.joinpath(*parts)

    def copy(self, stream: Any, path: Path, name: str) -> None:
        """A member's bytes to ``path``, counted against the budgets as they are read."""
        # A member named like a file before it ("a", then "a/b", or the reverse) is refused.
        clash = path.is_dir() or any(
            parent.exists() and not parent.is_dir() for parent in path.parents if self.tmp in parent.parents
        )
        if clash:
            raise CorpusError(f"{self.label}: member {name!r} clashes with another member's name")
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as out:
            while chunk := stream.read(1 << 20):
                self.bytes_left -= len(chunk)
                if self.bytes_left < 0:
                    raise CorpusError(f"{self.label}: unpacks to more than {self.max_bytes} bytes")
                if self.max_bytes - self.bytes_left > self.max_ratio * max(self.compressed, 1 << 20):
                    raise CorpusError(
                        f"{self.label}: compression ratio above {self.max_ratio} (archive bomb)"
                    )
                out.write(chunk)


def _zip_entry_count(path: Path) -> int | None:
    """The number of entries a zip's end-of-central-directory record (zip64 too) declares, read
    from at most the last 64 KiB plus the zip64 record; ``None`` when it cannot be found."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        f.seek(max(0, size - (65535 + 22)))
        tail = f.read()
        end = tail.rfind(b"PK\x05\x06")
        if end < 0 or end + 22 > len(tail):
            return None
        count = int.from_bytes(tail[end + 10 : end + 12], "little")
        if count != 0xFFFF:
            return count
        locator = end - 20
        if locator < 0 or tail[locator : locator + 4] != b"PK\x06\x07":
            return None
        offset = int.from_bytes(tail[locator + 8 : locator + 16], "little")
        if offset > size - 56:
            return None
        f.seek(offset)
        record = f.read(56)
        if record[:4] != b"PK\x06\x06":
            return None
        return int.from_bytes(record[32:40], "little")


def pack_corpus_archive(root: str | os.PathLike[str], *, sequences: bool = True) -> bytes:
    """A corpus folder as a zip archive in memory (the enrolment upload the service takes).

    Without ``sequences`` the archive holds the visemes, the mesh and a manifest that lists no
    sequences: what enrolment needs, a fraction of the bytes.
    """
    import io
    import zipfile

    folder = Path(root)
    manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
    if not sequences:
        manifest["sequences"] = []
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(folder.rglob("*")):
            rel = path.relative_to(folder).as_posix()
            if (
                not path.is_file()
                or rel == "manifest.json"
                or (not sequences and rel.startswith("sequences/"))
            ):
                continue
            zf.write(path, rel)
        zf.writestr("manifest.json", json.dumps(manifest))
    return buffer.getvalue()
