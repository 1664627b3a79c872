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
#: Bounds on what an archive's headers may say, checked by reading at most this much of a header
#: before any library reads it whole: a member name (path), a GNU long-name or pax header, the
#: folder depth. A corpus's names are short (``visemes/000.png``).
MAX_NAME_BYTES = 1024
MAX_HEADER_BYTES = 64 << 10
MAX_DEPTH = 16
#: How much of a name an error message shows.
SHOWN_NAME_CHARS = 120
_BLOCK = 512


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
            _scan_zip(source, unpacker)
            unpacker.unpack_zip(source)
        elif _is_tar(source):
            _scan_tar(source, unpacker)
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
    try:
        read_corpus(root, time_limit_s=max_validation_s)
    except CorpusError as exc:  # named inside the corpus: the server's folders are nobody's business
        raise CorpusError(str(exc).replace(f"{root.resolve()}/", "").replace(f"{root}/", "")) from None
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

        # The directory was walked within bounds first (_scan_zip): zipfile reads it whole.
        with zipfile.ZipFile(source) as zf:
            for info in zf.infolist():
                path = self.place(info.filename)
                mode = info.external_attr >> 16
                if path is None or info.is_dir():
                    continue
                if mode and (mode & 0o170000) not in (0, 0o100000):
                    raise CorpusError(f"{self.label}: member {shown(info.filename)} is not a regular file")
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
                    raise CorpusError(f"{self.label}: member {shown(member.name)} is not a regular file")
                extracted = tf.extractfile(member)
                if extracted is None:
                    raise CorpusError(f"{self.label}: member {shown(member.name)} cannot be read")
                with extracted:
                    self.copy(extracted, path, member.name)

    def place(self, name: str) -> Path | None:
        """Where member ``name`` goes (``None``: the archive's top itself)."""
        self.check_name(name)
        parts = [p for p in name.replace("\\", "/").split("/") if p not in ("", ".")]
        if not parts:
            return None
        if name.startswith(("/", "\\")) or ".." in parts or ":" in parts[0]:
            raise CorpusError(f"{self.label}: member {shown(name)} leaves the corpus folder")
        self.members_left -= 1
        if self.members_left < 0:
            raise CorpusError(f"{self.label}: more than {self.max_members} members")
        return self.tmp.joinpath(*parts)

    def check_name(self, name: str) -> None:
        """Refuse a member name longer than :data:`MAX_NAME_BYTES` or deeper than
        :data:`MAX_DEPTH` folders."""
        size = len(name.encode("utf-8", "surrogateescape"))
        if size > MAX_NAME_BYTES:
            raise CorpusError(
                f"{self.label}: a member name of {size} bytes (at most {MAX_NAME_BYTES}): {shown(name)}"
            )
        if name.replace("\\", "/").count("/") > MAX_DEPTH:
            raise CorpusError(f"{self.label}: member {shown(name)} is more than {MAX_DEPTH} folders deep")

    def copy(self, stream: Any, path: Path, name: str) -> None:
        """A member's bytes to ``path``, counted against the budgets as they are read."""
        # A member named like a file before it ("a", then "a/b", or the reverse) is refused.
        clash = path.is_dir() or any(
            parent.exists() and not parent.is_dir() for parent in path.parents if self.tmp in parent.parents
        )
        if clash:
            raise CorpusError(f"{self.label}: member {shown(name)} clashes with another member's name")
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


def shown(name: str) -> str:
    """A member name as error messages show it: quoted, at most :data:`SHOWN_NAME_CHARS`."""
    if len(name) <= SHOWN_NAME_CHARS:
        return repr(name)
    return repr(name[:SHOWN_NAME_CHARS]) + f"... ({len(name)} characters)"


def _is_tar(path: Path) -> bool:
    """A (possibly compressed) tar: the ``ustar`` magic of its first header, read through the
    decompressor without reading further."""
    try:
        with _decompressed(path) as stream:
            block = stream.read(_BLOCK)
    except (OSError, EOFError, ValueError):
        return False
    return len(block) == _BLOCK and block[257:262] == b"ustar"


def _decompressed(path: Path) -> Any:
    """``path`` opened through the decompressor its first bytes name (gzip, bzip2, xz), or as is."""
    import bz2
    import gzip
    import lzma

    with open(path, "rb") as f:
        magic = f.read(6)
    if magic.startswith(b"\x1f\x8b"):
        return gzip.open(path, "rb")
    if magic.startswith(b"BZh"):
        return bz2.open(path, "rb")
    if magic.startswith(b"\xfd7zXZ\x00"):
        return lzma.open(path, "rb")
    return open(path, "rb")  # noqa: SIM115  (returned to a with block)


def _tar_size(header: bytes) -> int:
    field = header[124:136]
    if field[0] & 0x80:  # base-256 (GNU): big-endian, the first byte's high bit the marker
        return int.from_bytes(bytes([field[0] & 0x7F]) + field[1:], "big")
    text = field.split(b"\0", 1)[0].strip()
    return int(text, 8) if text else 0


def _pax_size(record: bytes) -> int | None:
    """The ``size`` a pax extended header gives the next member, if any."""
    for line in record.split(b"\n"):
        _, _, keyword = line.partition(b" ")
        if keyword.startswith(b"size="):
            return int(keyword[5:])
    return None


def _scan_tar(source: Path, unpacker: _Unpacker) -> None:
    """Read a tar's headers within bounds before :mod:`tarfile` does: a GNU long-name or pax header
    above :data:`MAX_HEADER_BYTES`, a name above :data:`MAX_NAME_BYTES`, more members than
    allowed, or more bytes than allowed are refused having read at most one header's bound."""
    members = 0
    expanded = 0
    next_size: int | None = None
    with _decompressed(source) as stream:
        while True:
            header = stream.read(_BLOCK)
            if len(header) < _BLOCK or header == b"\0" * _BLOCK:
                # The end: read the rest (padding), so that a compressed stream checks its trailer
                # (a truncated .tar.gz raises here), within the byte budget.
                while chunk := stream.read(1 << 20):
                    expanded += len(chunk)
                    if expanded > unpacker.max_bytes:
                        raise CorpusError(
                            f"{unpacker.label}: unpacks to more than {unpacker.max_bytes} bytes"
                        )
                return
            try:
                size = _tar_size(header)
            except ValueError:
                raise CorpusError(f"{unpacker.label}: corrupt archive (a header's size)") from None
            kind = header[156:157]
            if kind in (b"L", b"K", b"x", b"g"):
                if size > MAX_HEADER_BYTES:
                    raise CorpusError(
                        f"{unpacker.label}: a member header of {size} bytes (at most {MAX_HEADER_BYTES})"
                    )
                data = stream.read(size)
                stream.read(-size % _BLOCK)
                if kind in (b"L", b"K"):
                    unpacker.check_name(data.rstrip(b"\0").decode("utf-8", "replace"))
                if kind == b"x":
                    try:
                        next_size = _pax_size(data)
                    except ValueError:
                        raise CorpusError(f"{unpacker.label}: corrupt archive (a pax size)") from None
                continue
            members += 1
            if members > unpacker.max_members:
                raise CorpusError(f"{unpacker.label}: more than {unpacker.max_members} members")
            size = size if next_size is None else next_size
            next_size = None
            expanded += size
            if expanded > unpacker.max_bytes:
                raise CorpusError(f"{unpacker.label}: unpacks to more than {unpacker.max_bytes} bytes")
            _skip(stream, size + (-size % _BLOCK))


def _skip(stream: Any, count: int) -> None:
    while count > 0:
        chunk = stream.read(min(count, 1 << 20))
        if not chunk:
            return
        count -= len(chunk)


def _scan_zip(source: Path, unpacker: _Unpacker) -> None:
    """Walk a zip's central directory entry by entry before :mod:`zipfile` reads it whole: more
    entries than allowed (whatever the end record says), an end record that declares fewer
    entries than the directory holds, or a name above :data:`MAX_NAME_BYTES` are refused, having
    read at most ``max_members`` entry headers."""
    layout = _zip_directory(source)
    if layout is None:
        return  # zipfile finds what is wrong
    declared, offset, size = layout
    if declared > unpacker.max_members:
        raise CorpusError(f"{unpacker.label}: more than {unpacker.max_members} members ({declared})")
    with open(source, "rb") as f:
        f.seek(offset)
        entries, read = 0, 0
        while read < size:
            fixed = f.read(46)
            if len(fixed) < 46 or fixed[:4] != b"PK\x01\x02":
                break
            n, m, k = (int.from_bytes(fixed[i : i + 2], "little") for i in (28, 30, 32))
            unpacker.check_name(f.read(n).decode("utf-8", "replace"))  # n < 64 KiB: bounded
            f.seek(m + k, os.SEEK_CUR)
            read += 46 + n + m + k
            entries += 1
            if entries > unpacker.max_members:
                raise CorpusError(f"{unpacker.label}: more than {unpacker.max_members} members")
    if entries != declared:
        raise CorpusError(
            f"{unpacker.label}: corrupt archive (the end record declares {declared} entries, "
            f"the directory holds {entries})"
        )


def _zip_directory(path: Path) -> tuple[int, int, int] | None:
    """What a zip's end-of-central-directory record (zip64 too) declares: the number of entries,
    where the central directory starts and its size, read from at most the last 64 KiB plus the
    zip64 record; ``None`` when it cannot be found. The start is where the directory really is
    (the end record's position less the directory's size), as :mod:`zipfile` finds it."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        base = max(0, size - (65535 + 22))
        f.seek(base)
        tail = f.read()
        end = tail.rfind(b"PK\x05\x06")
        if end < 0 or end + 22 > len(tail):
            return None
        count = int.from_bytes(tail[end + 10 : end + 12], "little")
        cd_size = int.from_bytes(tail[end + 12 : end + 16], "little")
        if count != 0xFFFF and cd_size != 0xFFFFFFFF:
            return count, max(0, base + end - cd_size), cd_size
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
        count = int.from_bytes(record[32:40], "little")
        cd_size = int.from_bytes(record[40:48], "little")
        return count, max(0, base + locator - 56 - cd_size), cd_size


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
