"""Speaker-model artifact files: the file adapter around :mod:`proto.artifact`.

Writes are atomic (temporary file in the same folder, fsync, rename), so a crash never leaves
a half-written artifact at the target path.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from proto.artifact import (
    MAX_ARTIFACT_BYTES,
    ArtifactError,
    SpeakerModel,
    artifact_from_bytes,
    artifact_to_bytes,
)

__all__ = ["load_artifact", "save_artifact", "write_atomically"]

ARTIFACT_SUFFIX = ".fcmodel"


def write_atomically(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file, fsync and rename."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(target.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return target


def save_artifact(path: str | os.PathLike[str], model: SpeakerModel) -> Path:
    """Serialise ``model`` to ``path`` atomically; returns the path."""
    return write_atomically(path, artifact_to_bytes(model))


def load_artifact(path: str | os.PathLike[str]) -> SpeakerModel:
    """Read and verify an artifact file.

    Raises
    ------
    ArtifactError
        As :func:`proto.artifact.artifact_from_bytes`, or when the file is missing or too large.
    """
    source = Path(path)
    try:
        size = source.stat().st_size
    except FileNotFoundError:
        raise ArtifactError(f"{source}: artifact file does not exist") from None
    if size > MAX_ARTIFACT_BYTES:
        raise ArtifactError(f"{source}: {size} bytes exceeds the artifact limit of {MAX_ARTIFACT_BYTES}")
    return artifact_from_bytes(source.read_bytes())
