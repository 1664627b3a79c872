"""Meeting rooms: their end-to-end keys (``service/rooms.py``, ``docs/deploy.md``)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Request, Response, status
from fastapi import Path as PathParam

from service import schemas
from service.records import AuditNote, ConflictError, InvitationRecord, NotFoundError
from service.rooms import RoomFullError, RotationsLimitedError, SpeakerTakenError
from service.routes.common import COMMON_RESPONSES, Member, ServicesDep, TenantKey

router = APIRouter(prefix="/v1/rooms", tags=["rooms"], responses=COMMON_RESPONSES)

RoomName = Annotated[str, PathParam(pattern=schemas.NAME_PATTERN, description="room name")]
ParticipantName = Annotated[
    str, PathParam(pattern=schemas.NAME_PATTERN, description="participant name, chosen by the client")
]


@router.post("/{room}/participants/{participant}", response_model=schemas.RoomKeys)
def join_room(
    room: RoomName,
    participant: ParticipantName,
    body: schemas.RoomJoin,
    member: Member,
    request: Request,
    services: ServicesDep,
) -> schemas.RoomKeys:
    """Join the room, or renew the lease: the room's current keys. A sender names its speaker
    and gets a key of its own; a participant not renewing within ``lease_s`` is taken as gone,
    and the room's keys rotate. A speaker's own key (``POST /v1/speakers/{s}/keys``) joins only
    to send as that speaker, and replaces at once a participant that joined with the same key
    (its encoder's previous run); with ``--senders-need-speaker-keys`` a tenant key joins only
    to receive."""
    assert member.tenant is not None
    if member.speaker is not None and body.speaker != member.speaker:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"this key is speaker {member.speaker}'s own: it joins a room only to send as {member.speaker}",
        )
    if (
        body.speaker is not None
        and member.speaker is None
        and request.app.state.settings.senders_need_speaker_keys
    ):
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"this service admits a sender only with its speaker's own key: send as {body.speaker} with a "
            f"key from POST /v1/speakers/{body.speaker}/keys",
        )
    if not services.store.invitations.admits(
        member.tenant,
        room,
        speaker=member.speaker,
        key_id=member.key_id,
        manager=member.speaker is None and member.role is None,
    ):
        who = f"speaker {member.speaker}" if member.speaker else f"key {member.key_id}"
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"room {room} is by invitation and {who} is not invited: a manager invites it with "
            f"POST /v1/rooms/{room}/invitations (or facecodec-rooms invite)",
        )
    if body.signing_key is not None and body.speaker is None:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT, "signing_key: only a sender (speaker) signs"
        )
    try:
        bundle = services.rooms.join(
            member.tenant,
            room,
            participant,
            speaker=body.speaker,
            caller=member.key_id,
            takeover=member.speaker is not None,
            signing_key=None if body.signing_key is None else bytes.fromhex(body.signing_key),
        )
    except SpeakerTakenError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    except RoomFullError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    doc = bundle.to_json()
    return schemas.RoomKeys(**doc, lease_s=services.rooms.lease_s)


@router.delete(
    "/{room}/participants/{participant}",
    status_code=204,
    response_class=Response,
    responses={429: {"model": schemas.Problem, "description": "this key leaves rooms too often"}},
)
def leave_room(
    room: RoomName, participant: ParticipantName, member: Member, services: ServicesDep
) -> Response:
    """Leave the room: its keys rotate. 404 when the participant is not in it (or, for a
    speaker's key, was not joined with that key); 429 when this key leaves rooms more than once
    a second (bursts of 10): every leave rotates a room."""
    assert member.tenant is not None
    joined_with = services.rooms.participant_caller(member.tenant, room, participant)
    if member.speaker is not None and joined_with != member.key_id:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"participant {participant} is not in room {room}")
    try:
        left = services.rooms.leave(member.tenant, room, participant, caller=member.key_id)
    except RotationsLimitedError as exc:
        raise HTTPException(
            status.HTTP_429_TOO_MANY_REQUESTS, str(exc), headers={"Retry-After": "1"}
        ) from None
    if not left:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"participant {participant} is not in room {room}")
    return Response(status_code=204)


# -- invitations ------------------------------------------------------------------------------------
InvitationId = Annotated[str, PathParam(pattern=r"^[0-9a-f]{32}$", description="invitation id")]


def _invitation_out(record: InvitationRecord) -> schemas.Invitation:
    return schemas.Invitation(
        id=record.id,
        room=record.room,
        speaker=record.speaker,
        key_id=record.key_id,
        created_by=record.created_by,
        created_at=record.created_at,
    )


def _manager(member: TenantKey) -> None:
    if member.role is not None:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "only a manager's key invites to rooms")


def _expel_uninvited(services: ServicesDep, tenant: str, room: str) -> int:
    """Remove the room's participants its invitations no longer admit (at once, not at their
    lease's end); the room's keys rotate."""
    invitations = services.store.invitations.of_room(tenant, room)
    if not invitations:
        return 0
    speakers = {i.speaker for i in invitations if i.speaker is not None}
    keys = {i.key_id for i in invitations if i.key_id is not None}
    managers = {k.id for k in services.store.tenants.keys(tenant) if k.role is None}

    def admitted(speaker: str | None, caller: str | None, speaker_key: bool) -> bool:
        if speaker_key:
            return speaker in speakers
        return caller in keys or caller in managers

    return services.rooms.expel_unless(tenant, room, admitted)


@router.post(
    "/{room}/invitations",
    status_code=201,
    response_model=schemas.Invitation,
    responses={404: {"model": schemas.Problem, "description": "no such speaker or tenant key"}},
)
def invite(
    room: RoomName, body: schemas.InvitationIn, member: TenantKey, services: ServicesDep
) -> schemas.Invitation:
    """Invite a speaker (its own keys may then join to send) or a tenant key (by id: it may then
    join to receive) to the room: from the first invitation on, the room admits only those
    invited and managers' keys, and the participants it no longer admits are removed at once.
    A manager's key only."""
    _manager(member)
    assert member.tenant is not None and member.key_id is not None
    try:
        record = services.store.invitations.invite(
            member.tenant,
            room,
            speaker=body.speaker,
            key_id=body.key_id,
            by=member.key_id,
            note=AuditNote(actor=member.actor, action="room.invite"),
        )
    except ValueError as exc:
        if isinstance(exc, ConflictError):
            raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
    except NotFoundError as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None
    _expel_uninvited(services, member.tenant, room)
    return _invitation_out(record)


@router.get("/{room}/invitations", response_model=list[schemas.Invitation])
def invitations(room: RoomName, member: TenantKey, services: ServicesDep) -> list[schemas.Invitation]:
    """The room's invitations (none: the room is open to every key of the tenant)."""
    assert member.tenant is not None
    return [_invitation_out(r) for r in services.store.invitations.of_room(member.tenant, room)]


@router.delete("/{room}/invitations/{invitation}", response_model=schemas.Invitation)
def uninvite(
    room: RoomName, invitation: InvitationId, member: TenantKey, services: ServicesDep
) -> schemas.Invitation:
    """Withdraw an invitation: who it admitted is removed from the room at once (its keys
    rotate). When it was the last one the room is open again. A manager's key only."""
    _manager(member)
    assert member.tenant is not None
    try:
        record = services.store.invitations.revoke(
            member.tenant, room, invitation, note=AuditNote(actor=member.actor, action="room.uninvite")
        )
    except NotFoundError as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None
    _expel_uninvited(services, member.tenant, room)
    return _invitation_out(record)
