"""Meeting rooms: their end-to-end keys (``service/rooms.py``, ``docs/deploy.md``)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Request, Response, status
from fastapi import Path as PathParam

from service import schemas
from service.rooms import RoomFullError, RotationsLimitedError, SpeakerTakenError
from service.routes.common import COMMON_RESPONSES, Member, ServicesDep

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
