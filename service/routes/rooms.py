"""Meeting rooms: their end-to-end keys (``service/rooms.py``, ``docs/deploy.md``)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Response, status
from fastapi import Path as PathParam

from service import schemas
from service.rooms import RoomFullError, SpeakerTakenError
from service.routes.common import COMMON_RESPONSES, ServicesDep, Tenant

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
    tenant: Tenant,
    services: ServicesDep,
) -> schemas.RoomKeys:
    """Join the room, or renew the lease: the room's current keys. A sender names its speaker
    and gets a key of its own; a participant not renewing within ``lease_s`` is taken as gone,
    and the room's keys rotate."""
    try:
        bundle = services.rooms.join(tenant, room, participant, speaker=body.speaker)
    except SpeakerTakenError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    except RoomFullError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    doc = bundle.to_json()
    return schemas.RoomKeys(**doc, lease_s=services.rooms.lease_s)


@router.delete("/{room}/participants/{participant}", status_code=204, response_class=Response)
def leave_room(
    room: RoomName, participant: ParticipantName, tenant: Tenant, services: ServicesDep
) -> Response:
    """Leave the room: its keys rotate at once. 404 when the participant is not in it."""
    if not services.rooms.leave(tenant, room, participant):
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"participant {participant} is not in room {room}")
    return Response(status_code=204)
