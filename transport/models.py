"""Getting speaker models to encoders and decoders: over zenoh from the service, from a local
artifact file, and a cache of verified artifacts by version id.

Bytes from the network are parsed (:func:`proto.artifact.artifact_from_bytes` verifies the content
hash), never trusted; a model asked for by version must have that version id.
"""

from __future__ import annotations

import time
from pathlib import Path

from proto.artifact import ArtifactError, SpeakerModel, artifact_from_bytes
from proto.keys import CURRENT, check_name, model_key
from transport.artifact_files import ARTIFACT_SUFFIX, load_artifact, save_artifact
from transport.session import Session

__all__ = ["ModelCache", "ModelUnavailableError", "fetch_model"]


class ModelUnavailableError(RuntimeError):
    """No model could be had (service absent, unknown speaker or version, bad bytes).
    ``answered``: the service answered (with an error or bad bytes), rather than nobody."""

    def __init__(self, message: str, *, answered: bool = False) -> None:
        super().__init__(message)
        self.answered = answered


def fetch_model(
    session: Session,
    *,
    tenant: str,
    speaker: str,
    version: str = CURRENT,
    timeout_s: float = 5.0,
    attempts: int = 1,
    backoff_s: float = 0.5,
) -> SpeakerModel:
    """Query the service's model queryable (``facecodec/<tenant>/models/<speaker>/<version>``).

    Tries up to ``attempts`` times while nobody answers, waiting ``backoff_s``, doubling up to 5 s,
    between tries (bounded); an answer that is not a model (the service has none at this key)
    ends the tries at once.

    Raises
    ------
    ModelUnavailableError
        With the service's error message (``answered``), or "no reply" when nobody answered.
    """
    key = model_key(tenant, speaker, version)
    reason = "no reply (is the service running and reachable?)"
    answered = False
    wait = backoff_s
    for attempt in range(max(1, attempts)):
        if answered:
            break
        if attempt:
            time.sleep(wait)
            wait = min(2 * wait, 5.0)
        for reply in session.query_all(key, timeout_s=timeout_s):
            answered = True
            if not reply.ok:
                reason = reply.text()
                continue
            try:
                model = artifact_from_bytes(reply.payload)
            except ArtifactError as exc:
                reason = f"the reply is not a valid artifact: {exc}"
                continue
            if version != CURRENT and model.version_id != version:
                reason = f"asked for version {version}, got {model.version_id}"
                continue
            return model
    raise ModelUnavailableError(f"{key}: {reason}", answered=answered)


class ModelCache:
    """Verified artifacts under ``root``, one file per tenant, speaker and version id
    (``<tenant>/<speaker>/<version>.fcmodel``, atomic writes).

    The cache binds a model to the speaker it was fetched for (from the service, which alone may
    answer model queries: ``transport/access.py``): a version cached for one speaker is not found
    for another, so a participant naming someone else's model version is not shown with their
    face (it would have to be fetched for that name, and the service has no such model)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def path(self, version: str, *, tenant: str, speaker: str) -> Path:
        if len(version) != 64 or any(c not in "0123456789abcdef" for c in version):
            raise ValueError(f"not a model version id: {version!r}")
        check_name(tenant, what="tenant")
        check_name(speaker, what="speaker")
        return self.root / tenant / speaker / f"{version}{ARTIFACT_SUFFIX}"

    def get(self, version: str, *, tenant: str, speaker: str) -> SpeakerModel | None:
        """The model of this version cached for this speaker, or None (a corrupt file is removed)."""
        path = self.path(version, tenant=tenant, speaker=speaker)
        if not path.exists():
            return None
        try:
            model = load_artifact(path)
        except ArtifactError:
            path.unlink(missing_ok=True)
            return None
        return model if model.version_id == version else None

    def put(self, model: SpeakerModel, *, tenant: str, speaker: str) -> Path:
        """Keep ``model`` as the one fetched for ``speaker`` of ``tenant``."""
        path = self.path(model.version_id, tenant=tenant, speaker=speaker)
        path.parent.mkdir(parents=True, exist_ok=True)
        return save_artifact(path, model)
