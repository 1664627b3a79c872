"""The HTTP edge's request and response bodies (pydantic; nowhere else in the code base)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

NAME_PATTERN = r"^[a-z0-9][a-z0-9_-]{0,63}$"
VERSION_PATTERN = r"^([0-9a-f]{64}|current)$"
Name = Annotated[
    str, Field(pattern=NAME_PATTERN, description="1-64 of a-z 0-9 _ -, starting with a letter or digit")
]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TenantCreate(Strict):
    name: Name


class Tenant(Strict):
    name: str
    created_at: float


class KeyIssued(Strict):
    id: str
    tenant: str
    key: str = Field(description="The bearer token; shown once, stored only as a hash")
    created_at: float
    speaker: str | None = Field(default=None, description="A speaker key's speaker (it only sends as it)")
    role: str | None = Field(default=None, description="'member' (changes only its own speakers) or none")


class Key(Strict):
    id: str
    tenant: str
    created_at: float
    revoked_at: float | None
    speaker: str | None = None
    role: str | None = None


class KeyCreate(Strict):
    role: Literal["manager", "member"] = Field(
        default="manager",
        description="a manager changes any speaker of the tenant; a member only the speakers it creates",
    )


class AuditEntry(Strict):
    at: float
    actor: str = Field(description="the id of the key that made the change, or 'admin'")
    action: str
    speaker: str | None
    detail: str


class SpeakerCreate(Strict):
    name: Name


class Speaker(Strict):
    name: str
    created_at: float
    current_version: str | None


class QualityOverride(Strict):
    """An administrator's override of a quality-gate refusal."""

    reason: str
    overrides_job: str | None


class OverrideCreate(Strict):
    """Why the refused corpus should be built anyway (kept with the job and the model)."""

    reason: Annotated[str, Field(min_length=10, max_length=500)]


class Job(Strict):
    id: str
    speaker: str
    state: str = Field(description="queued, running, succeeded, failed or cancelled")
    stage: str
    percent: float
    error: str | None
    version_id: str | None
    report: dict[str, Any] | None
    log: str
    created_at: float
    updated_at: float
    quality_override: QualityOverride | None = Field(
        default=None, description="set when an administrator built this job despite the quality gate"
    )


class Model(Strict):
    version_id: str
    sha256: str = Field(description="sha256 of the artifact bytes")
    size_bytes: int
    created_at: float
    current: bool
    job_id: str | None
    report: dict[str, Any]


class CurrentVersion(Strict):
    version_id: Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]


class Health(Strict):
    """The service's health: ``status`` for anyone; the details only with the admin key."""

    status: str = Field(description="ok, or degraded (then the answer is 503)")
    database: bool | None = None
    zenoh: bool | None = None
    queued_builds: int | None = None
    free_mb: float | None = Field(default=None, description="free space where the data directory lives, MB")
    blob_store: bool | None = Field(default=None, description="the blob store is there and writable")
    build_workers: int | None = Field(default=None, description="build worker threads alive")
    problems: list[str] | None = Field(default=None, description="what is degraded (with the admin key)")


class Problem(Strict):
    detail: str


class FieldError(Strict):
    loc: list[str]
    msg: str
    type: str


class ValidationProblem(Strict):
    """A 422: the request (or the uploaded corpus) is invalid; ``detail`` says where and what."""

    detail: str
    errors: list[FieldError] = Field(
        default_factory=list, description="per field, for a request that does not validate"
    )


class RoomJoin(Strict):
    speaker: Name | None = Field(
        default=None, description="the speaker this participant sends as (an encoder); omit to receive only"
    )
    signing_key: str | None = Field(
        default=None,
        pattern="^[0-9a-f]{64}$",
        description="a sender's Ed25519 public key (64 hex digits): receivers then accept only the frames "
        "it signs (proto/SPEC.md, sender signatures); renewing with another key is a leave and a new join",
    )


class SenderKeyOut(Strict):
    speaker: str
    kid: int = Field(description="SFrame key id: epoch * 256 + slot")
    key: str = Field(description="SFrame base key, hex")
    model_version: str | None = Field(description="the model version the service vouches for this speaker")
    signing_key: str | None = Field(
        description="the sender's Ed25519 public key, hex, when it signs its frames"
    )
    issued_at: float = Field(description="when this key was issued (unix seconds): bounds its counters")


class RoomKeys(Strict):
    tenant: str
    room: str
    epoch: int = Field(description="grows by one whenever a participant leaves (every key is replaced)")
    suite: int = Field(description="SFrame cipher suite (RFC 9605): 3 = AES_128_CTR_HMAC_SHA256_32")
    senders: list[SenderKeyOut]
    own: SenderKeyOut | None = Field(description="the caller's sending key, when it joined as a sender")
    lease_s: float = Field(description="join again within this many seconds, or be taken as gone")
    session: str = Field(description="the service instance that issued these keys (a restart changes it)")


class ZenohTicket(Strict):
    ticket: str = Field(description="opens the tenant's zenoh bridge: wss://<host><path>?ticket=<ticket>")
    expires_at: int = Field(description="unix seconds after which the bridge refuses it")
    path: str = Field(description="the tenant's bridge behind the HTTPS edge, e.g. /zenoh/acme/")


class InvitationIn(Strict):
    speaker: Name | None = Field(
        default=None, description="invite this speaker: its own keys may join to send"
    )
    key_id: str | None = Field(
        default=None,
        pattern=r"^[0-9a-f]{16}$",
        description="invite this tenant key (its id): it may join to receive",
    )


class Invitation(Strict):
    id: str
    room: str
    speaker: str | None
    key_id: str | None
    created_by: str = Field(description="the id of the key that invited")
    created_at: float
