"""zenoh key expressions: the one place where facecodec names them.

Every key starts with ``facecodec/<tenant>/`` so that zenoh's access control at the router can
confine a tenant's sessions to ``facecodec/<tenant>/**``.

============================================  ===============================================
``facecodec/<tenant>/models/<speaker>/<ver>``  queryable (service): artifact bytes of a version
``facecodec/<tenant>/models/<speaker>/current`` queryable (service): the current version's bytes
``facecodec/<tenant>/service/<instance>``      liveliness token of a running service
``…/rooms/<room>/<speaker>/params``           publication: binary parameter frames (proto/SPEC.md)
``…/rooms/<room>/<speaker>/fap``              publication: the standard FAP stream, one text frame each
``…/rooms/<room>/<speaker>/presence``         liveliness token while the speaker's encoder runs
``…/rooms/<room>/<speaker>/info``             queryable (encoder): JSON, the model version and stream
``…/rooms/<room>/<speaker>/keyframe``         queryable (encoder): a query makes the next frame a key frame
``…/rooms/<room>/<speaker>/signature``        publication: the sender's signatures of its params frames
``…/rooms/<room>/<speaker>/hashes/<kid>/<n>`` queryable (encoder): the frame hashes a signature covers
``…/rooms/<room>/<speaker>/sign``             queryable (encoder): a query makes it sign what it sent at once
============================================  ===============================================

(``…`` is ``facecodec/<tenant>``.)

Tenants, speakers and rooms are names of 1-64 characters from ``a-z 0-9 _ -`` starting with a
letter or digit (:func:`check_name`): never a ``/``, ``*``, ``$``, ``?`` or ``#``, so a name can
never widen a key expression. Model versions are 64 lower-case hex digits (the artifact's
version id). The service's own liveliness token lives under the reserved tenant ``_service``
(``facecodec/_service/<instance>``) because it serves every tenant.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = [
    "ROOT",
    "CURRENT",
    "MODELS_QUERYABLE",
    "SERVICE_LIVELINESS",
    "check_name",
    "model_key",
    "parse_model_key",
    "service_liveliness_key",
    "RoomKeys",
]

ROOT = "facecodec"
CURRENT = "current"
_NAME = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}")
_VERSION = re.compile(r"[0-9a-f]{64}")
#: What the service declares its model queryable on.
MODELS_QUERYABLE = f"{ROOT}/*/models/*/*"
#: What clients watch to know a service is up.
SERVICE_LIVELINESS = f"{ROOT}/_service/*"


def check_name(value: str, *, what: str = "name") -> str:
    """``value`` when it is a valid tenant, speaker or room name; ``ValueError`` naming it otherwise."""
    if not isinstance(value, str) or not _NAME.fullmatch(value):
        raise ValueError(
            f"{what} {value!r}: expected 1-64 characters from a-z 0-9 _ -, starting with a letter or digit"
        )
    return value


def model_key(tenant: str, speaker: str, version: str = CURRENT) -> str:
    """The key of one model version (or of ``current``)."""
    check_name(tenant, what="tenant")
    check_name(speaker, what="speaker")
    if version != CURRENT and not _VERSION.fullmatch(version):
        raise ValueError(f"model version {version!r}: expected 64 hex digits or {CURRENT!r}")
    return f"{ROOT}/{tenant}/models/{speaker}/{version}"


def parse_model_key(key: str) -> tuple[str, str, str]:
    """``(tenant, speaker, version)`` of a concrete model key; ``ValueError`` if it is not one."""
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "models":
        raise ValueError(f"not a model key: {key!r}")
    _, tenant, _, speaker, version = parts
    model_key(tenant, speaker, version)  # validates every part
    return tenant, speaker, version


def service_liveliness_key(instance: str) -> str:
    """The liveliness token of one service instance."""
    check_name(instance, what="service instance")
    return f"{ROOT}/_service/{instance}"


@dataclass(frozen=True, slots=True)
class RoomKeys:
    """The keys of one room of one tenant."""

    tenant: str
    room: str

    def __post_init__(self) -> None:
        check_name(self.tenant, what="tenant")
        check_name(self.room, what="room")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.tenant}/rooms/{self.room}"

    def _speaker(self, speaker: str, leaf: str) -> str:
        check_name(speaker, what="speaker")
        return f"{self.prefix}/{speaker}/{leaf}"

    def params(self, speaker: str) -> str:
        return self._speaker(speaker, "params")

    def fap(self, speaker: str) -> str:
        return self._speaker(speaker, "fap")

    def presence(self, speaker: str) -> str:
        return self._speaker(speaker, "presence")

    def info(self, speaker: str) -> str:
        return self._speaker(speaker, "info")

    def keyframe(self, speaker: str) -> str:
        return self._speaker(speaker, "keyframe")

    def signature(self, speaker: str) -> str:
        return self._speaker(speaker, "signature")

    def sign(self, speaker: str) -> str:
        return self._speaker(speaker, "sign")

    def hashes(self, speaker: str, kid: int | None = None, last: int | None = None) -> str:
        """The hash lists of ``speaker``'s signed periods (``proto/signing.py``): one period's
        key, or (no ``kid``) the queryable's ``…/hashes/**``."""
        if kid is None or last is None:
            return self._speaker(speaker, "hashes/**")
        return self._speaker(speaker, f"hashes/{int(kid)}/{int(last)}")

    @staticmethod
    def parse_hashes(key: str) -> tuple[int, int]:
        """``(kid, last)`` of a concrete ``hashes`` key; ``ValueError`` otherwise."""
        parts = key.rsplit("/", 3)
        if len(parts) != 4 or parts[1] != "hashes" or not parts[2].isdigit() or not parts[3].isdigit():
            raise ValueError(f"not a hashes key: {key!r}")
        if len(parts[2]) > 20 or len(parts[3]) > 20:
            raise ValueError(f"hashes key {key!r}: numbers too long")
        return int(parts[2]), int(parts[3])

    @property
    def all_presence(self) -> str:
        """What a decoder watches to see who is in the room."""
        return f"{self.prefix}/*/presence"

    def speaker_of(self, key: str) -> str:
        """The speaker of a concrete key in this room; ``ValueError`` otherwise."""
        head = self.prefix + "/"
        if not key.startswith(head):
            raise ValueError(f"{key!r} is not a key of room {self.room!r}")
        parts = key[len(head) :].split("/")
        if len(parts) != 2:
            raise ValueError(f"{key!r} is not a speaker key")
        return check_name(parts[0], what="speaker")
